"""Shared by the trajectory-log and viewer tests: one short logged run per test process.

Four 'paper' scenarios (both sides, 1 km past the conflict point so that each flight is
about 250 s), batch size 3 so that the run has two batches (one padded); even rows hold the
route (NMAC), odd rows turn 30 deg (resolved).
"""

import json
import os

import torch

import fe3lite
from fe3lite import tracklog

PARAMS = {"side": "both", "distance_past_conflict_m": 1000.0}
SEED = 7
ORIGIN = (52.0, 4.5, 10.0)
_cache = {}


def mixed_policy(sim):
    a = torch.full((sim.batch_size,), 45, dtype=torch.int64, device=sim.device)
    a[1::2] = 75
    return a


def short_log(tmp_path_factory):
    """(path, outcomes, sim, scenarios) of the shared short run, written once per process."""
    if "log" not in _cache:
        d = tmp_path_factory.mktemp("tracklog")
        path = os.path.join(d, "eval.mcap")
        scen = fe3lite.generate("paper", 4, seed=SEED, params=PARAMS)
        sim = fe3lite.Simulator(3)
        out = tracklog.log_rollout(sim, scen, mixed_policy, path, {"run": "test", "seed": SEED}, origin=ORIGIN)
        _cache["log"] = (path, out, sim, scen)
    return _cache["log"]


MULTI_K = 3
MULTI_PARAMS = {"n_intruders": MULTI_K, "crossing_distance_m": [1500.0, 4500.0], "paper": PARAMS}


def multi_log(tmp_path_factory):
    """(path, recorder, truth, scenarios) of a short K = 3 run ('multi' family, 4 scenarios,
    batch 3: two batches, one padded; a segment per simulator call), written once per process. truth[sid] lists what the
    simulator held after every reset/step/flyout call for that scenario: (time_s,
    intruders (K, len(layout.INTRUDER)), primary, pairwise intr_x, intr_y)."""
    if "multi" not in _cache:
        from fe3lite import rollout
        from fe3lite.layout import S

        d = tmp_path_factory.mktemp("tracklog_multi")
        path = os.path.join(d, "multi.mcap")
        scen = fe3lite.generate("multi", 4, seed=SEED, params=MULTI_PARAMS)
        sim = fe3lite.Simulator(3, fe3lite.SimConfig(n_intruders=MULTI_K))
        truth = {}
        first = [0]
        # flush_interval_s=0: a segment per simulator call, whatever the machine's speed
        with tracklog.TrackLogger(path, metadata={"run": "multi"}, origin=ORIGIN, scenarios=scen,
                                  recorder=tracklog.TrackRecorder(), flush_interval_s=0) as log:
            def hook(kind, s, rows):
                log(kind, s, rows)
                if kind == "reset" and truth:
                    first[0] += s.batch_size
                if kind == "end":
                    return
                st, it, pr = s.state.cpu().numpy(), s.intruders.cpu().numpy(), s.primary.cpu().numpy()
                for r in range(rows):
                    truth.setdefault(first[0] + r, []).append(
                        (float(st[r, S.time_s]), it[r].copy(), int(pr[r]), float(st[r, S.intr_x]),
                         float(st[r, S.intr_y])))

            rollout.run(sim, scen, mixed_policy, flyout=True, on_event=hook)
        _cache["multi"] = (path, log.recorder, truth, scen)
    return _cache["multi"]


def rewrite_log(src, dst, *, meta=None, message=None):
    """Copy an MCAP log, changing the fe3lite.run metadata and/or messages ((topic, dict) -> dict,
    or None to leave the message out)."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(src, "rb") as f:
        r = make_reader(f)
        summary = r.get_summary()
        msgs = list(r.iter_messages(log_time_order=False))
        metas = [(m.name, dict(m.metadata)) for m in r.iter_metadata()]
    with open(dst, "wb") as f:
        w = Writer(f)
        w.start()
        sids = {k: w.register_schema(s.name, s.encoding, s.data) for k, s in summary.schemas.items()}
        cids = {k: w.register_channel(c.topic, c.message_encoding, sids[c.schema_id])
                for k, c in summary.channels.items()}
        for name, md in metas:
            w.add_metadata(name, {**md, **(meta or {})} if name == "fe3lite.run" else md)
        for _, c, m in msgs:
            data = m.data
            if message is not None:
                changed = message(c.topic, json.loads(data))
                if changed is None:
                    continue
                data = json.dumps(changed).encode()
            w.add_message(cids[c.id], m.log_time, data, m.publish_time)
        w.finish()
    return dst
