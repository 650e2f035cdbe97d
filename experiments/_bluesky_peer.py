"""BlueSky side of ``bench_bluesky.py``: fly one traffic file in BlueSky, print one JSON line.

Runs in its own environment (BlueSky 1.1.1 needs NumPy < 2.4; see docs/dense.md), started
by the benchmark as

    uv run --no-project --with bluesky-simulator==1.1.1 --with 'numpy<2.4' \\
        python experiments/_bluesky_peer.py TRAFFIC.npz --cd STATEBASED --geo numpy --steps 10

It imports nothing from fe3lite. The traffic file holds x, y, z (m, east/north/up), vx, vy
(m/s) of every aircraft and the protected zone and look-ahead; positions are placed on
BlueSky's sphere around (0 N, 0 E) with the radius BlueSky's flat-earth geometry uses.
BlueSky is a process-wide singleton: one simulation per process, so every configuration is
its own run of this script.
"""

import argparse
import json
import sys
import time


def _parser():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("traffic", help=".npz written by bench_bluesky.py")
    p.add_argument("--cd", choices=("STATEBASED", "CSTATEBASED"), default="STATEBASED")
    p.add_argument("--geo", choices=("numpy", "compiled"), default="numpy",
                   help="numpy: import bluesky.tools.geo before bs.init (Python geo helpers); compiled: after "
                        "(bs.init's settings select the compiled _cgeo helpers)")
    p.add_argument("--reso", choices=("OFF", "MVP"), default="OFF")
    p.add_argument("--steps", type=int, default=10, help="timed steps of 1 s")
    p.add_argument("--warmup", type=int, default=2)
    p.add_argument("--repeats", type=int, default=3, help="timed blocks of --steps; the median is reported")
    p.add_argument("--wind-probe", action="store_true",
                   help="only define a wind and ask for it at one position (BlueSky's GETWIND path), report the result")
    p.add_argument("--pairs-at", type=int, nargs="*", default=[0],
                   help="report BlueSky's conflict pairs after these many untimed steps (CD only)")
    return p


def main(argv=None):
    args = _parser().parse_args(argv)
    if args.geo == "numpy":
        import bluesky.tools.geo  # noqa: F401  (first import, before bs.init: Python geo helpers)
    import numpy as np
    import bluesky as bs

    bs.init(mode="sim", detached=True)
    from bluesky.tools import aero, geo
    from bluesky.traffic.asas import ConflictDetection

    if args.wind_probe:
        print(json.dumps({"numpy": np.__version__, "bluesky": _version("bluesky-simulator"), "wind_probe": _wind_probe()}))
        return
    d = np.load(args.traffic)
    x, y, z, vx, vy = (d[k].astype(np.float64) for k in ("x", "y", "z", "vx", "vy"))
    rpz, hpz, look = float(d["rpz_m"]), float(d["hpz_m"]), float(d["lookahead_s"])
    n = len(x)
    re = 6371000.0                       # the radius of BlueSky's kwikqdrdist flat-earth geometry
    lat = np.degrees(y / re)
    lon = np.degrees(x / re)
    hdg = np.degrees(np.arctan2(vx, vy)) % 360.0
    tas = np.hypot(vx, vy)
    cas = aero.vtas2cas(tas, z)
    for cmd in ("DT 1", f"CDMETHOD {args.cd}", f"ZONER {rpz / aero.nm!r}", f"ZONEDH {hpz / aero.ft!r}",
                f"DTLOOK {look!r}", f"RESO {args.reso}", "ASAS ON"):
        bs.stack.stack(cmd)
    bs.sim.step()
    ids = [f"A{i:06d}" for i in range(n)]
    bs.traf.cre(ids, "EC35", lat, lon, hdg, z, cas)
    index = {a: i for i, a in enumerate(ids)}
    cd = ConflictDetection.selected() if hasattr(ConflictDetection, "selected") else type(bs.traf.cd)
    info = {"n": n, "cd": args.cd, "geo": args.geo, "reso": args.reso, "cd_class": type(bs.traf.cd).__name__,
            "geo_kwikqdrdist": getattr(geo.kwikqdrdist_matrix, "__module__", "?"),
            "bluesky": _version("bluesky-simulator"), "numpy": np.__version__, "python": sys.version.split()[0],
            "selected": getattr(cd, "__name__", str(cd))}

    def pairs_now():
        out = bs.traf.cd.detect(bs.traf, bs.traf, bs.traf.cd.rpz, bs.traf.cd.hpz, bs.traf.cd.dtlookahead)
        return sorted({tuple(sorted((index[a], index[b]))) for a, b in out[0]})

    pairs = {}
    done = 0
    for k in sorted(set(args.pairs_at)):
        while done < k:
            bs.sim.step()
            done += 1
        pairs[str(k)] = pairs_now()
    if args.reso == "MVP" and done:
        raise SystemExit("--pairs-at > 0 with MVP would report pairs of resolved traffic; use --reso OFF")
    for _ in range(args.warmup):
        bs.sim.step()
    rates, cpu_rates = [], []
    for _ in range(args.repeats):
        t0, c0 = time.perf_counter(), time.process_time()
        for _ in range(args.steps):
            bs.sim.step()
        wall, cpu = time.perf_counter() - t0, time.process_time() - c0
        rates.append(n * args.steps / wall)
        cpu_rates.append(n * args.steps / max(cpu, 1e-9))
    rates.sort()
    cpu_rates.sort()
    info.update({"steps": args.steps, "repeats": args.repeats, "aircraft_steps_per_s": rates[len(rates) // 2],
                 "aircraft_steps_per_s_all": rates, "aircraft_steps_per_cpu_s": cpu_rates[len(cpu_rates) // 2], "pairs": pairs, "ntraf_end": int(bs.traf.ntraf),
                 "confpairs_all": len(bs.traf.cd.confpairs_all), "lospairs_all": len(bs.traf.cd.lospairs_all)})
    print(json.dumps(info))


def _wind_probe():
    """One wind point, then the wind at one position: windfield.getdata's scalar return path."""
    import bluesky as bs

    bs.stack.stack("WIND 0 0 270 10")
    bs.sim.step()
    try:
        vn, ve = bs.traf.wind.getdata(0.0, 0.0, 100.0)
        return f"ok: wind north {vn:.3f} m/s, east {ve:.3f} m/s"
    except Exception as e:  # noqa: BLE001 - the probe reports whatever BlueSky raises
        return f"{type(e).__name__}: {e}"


def _version(dist):
    from importlib import metadata

    try:
        return metadata.version(dist)
    except metadata.PackageNotFoundError:
        return None


if __name__ == "__main__":
    main()
