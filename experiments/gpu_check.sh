#!/usr/bin/env bash
# Check the CUDA path on a machine with an NVIDIA GPU, in under 10 minutes:
#   1. print the driver, torch's CUDA version and the arch Taichi starts on;
#   2. run the gpu-marked tests (pytest -m gpu -rs); any skip counts as a failure, because a
#      driver too old for torch's CUDA makes torch.cuda.is_available() False and every GPU
#      test skip, which would look green;
#   3. train the tiny preset on cuda for one epoch, then --resume it to the second;
#   4. run bench_sim --arch cuda (B = 4096, 65536, 1048576), bench_ipc --arch cuda and
#      bench_train --device cuda;
#   5. print one summary table and one JSON line.
# Without a GPU it says so and exits 0 at once.
#
#   bash experiments/gpu_check.sh
#
# Logs and the run go to $GPU_CHECK_DIR (default: a new temporary directory, printed).
# The project's Python is `uv run --frozen python`; set GPU_CHECK_PYTHON to use another.
# Exit status: 0 when every check passed (or there is no GPU), 1 when one failed.
set -u
cd "$(dirname "$0")/.."

gpus=""
if command -v nvidia-smi >/dev/null 2>&1; then
    gpus=$(nvidia-smi --query-gpu=name,driver_version --format=csv,noheader 2>/dev/null || true)
fi
if [ -z "$gpus" ] && ! ls /dev/nvidia[0-9]* >/dev/null 2>&1; then
    echo "gpu_check: no GPU on this machine (no NVIDIA device, nvidia-smi lists none): nothing to check"
    echo '{"bench": "gpu_check", "gpu": null, "ok": null, "reason": "no GPU on this machine"}'
    exit 0
fi

PY=${GPU_CHECK_PYTHON:-"uv run --frozen python"}
DIR=${GPU_CHECK_DIR:-$(mktemp -d -t fe3lite-gpu-check-XXXXXX)}
mkdir -p "$DIR"
: > "$DIR/steps.tsv"
echo "$gpus" > "$DIR/nvidia_smi.txt"
cat /proc/driver/nvidia/version > "$DIR/driver.txt" 2>/dev/null || true
echo "gpu_check: logs in $DIR"
deadline=$(( $(date +%s) + 570 ))        # every step together stays under 10 minutes

step() {    # step NAME LIMIT_S COMMAND...: run with a time limit, log to $DIR/NAME.log
    local name=$1 limit=$2
    shift 2
    local left=$(( deadline - $(date +%s) ))
    if [ "$left" -lt 15 ]; then
        printf '%s\tskipped\t0\n' "$name" >> "$DIR/steps.tsv"
        echo "gpu_check: $name: not run, the 10-minute budget is spent"
        return
    fi
    [ "$limit" -gt "$left" ] && limit=$left
    local t0
    t0=$(date +%s%N)
    timeout -k 10 "$limit" "$@" > "$DIR/$name.log" 2>&1
    local rc=$?
    local ms=$(( ($(date +%s%N) - t0) / 1000000 ))
    printf '%s\t%s\t%s\n' "$name" "$rc" "$ms" >> "$DIR/steps.tsv"
    echo "gpu_check: $name: exit $rc after $(( ms / 1000 )) s"
}

step environment 60 $PY -c '
import json, torch
info = {"torch": torch.__version__, "torch_cuda": torch.version.cuda, "cuda_available": torch.cuda.is_available(),
        "device_count": torch.cuda.device_count() if torch.cuda.is_available() else 0}
if info["cuda_available"]:
    info["gpu"] = torch.cuda.get_device_name(0)
    info["capability"] = ".".join(map(str, torch.cuda.get_device_capability(0)))
import fe3lite
try:
    rt = fe3lite.runtime.init("cuda")
    info.update(backend=rt.backend, taichi_arch=rt.taichi_arch, taichi=rt.taichi_version)
except RuntimeError as e:
    info["taichi_error"] = str(e)
print(json.dumps(info))
raise SystemExit(0 if info.get("taichi_arch") == "cuda" else 1)'
step gpu_tests 240 $PY -m pytest -m gpu -rs -p no:cacheprovider --junitxml="$DIR/gpu_tests.xml" tests
TRAIN=(experiments/train.py --preset tiny --name gpu-check --out "$DIR/runs" --no-progress --set device=cuda)
step train 90 $PY "${TRAIN[@]}" --set epochs=1
step train_resume 90 $PY "${TRAIN[@]}" --set epochs=2 --resume
step bench_sim 120 $PY experiments/bench_sim.py --arch cuda --sizes 4096,65536,1048576 --repeats 3
step bench_ipc 90 $PY experiments/bench_ipc.py --arch cuda --repeats 7
step bench_train 90 $PY experiments/bench_train.py --device cuda

GPU_CHECK_DIR="$DIR" $PY - <<'EOF'
"""The summary table and JSON line of experiments/gpu_check.sh, from the logs in GPU_CHECK_DIR."""
import json
import os
import xml.etree.ElementTree as ET

d = os.environ["GPU_CHECK_DIR"]


def text(name):
    try:
        with open(os.path.join(d, name)) as f:
            return f.read()
    except OSError:
        return ""


def last_json(name):
    for line in reversed(text(name).strip().splitlines()):
        try:
            return json.loads(line)
        except ValueError:
            continue
    return None


steps = {}
for line in text("steps.tsv").splitlines():
    name, rc, ms = line.split("\t")
    steps[name] = {"rc": None if rc == "skipped" else int(rc), "seconds": int(ms) / 1e3}
env = last_json("environment.log") or {}
smi = text("nvidia_smi.txt").strip().splitlines()[0].rsplit(",", 1) if text("nvidia_smi.txt").strip() else [""]
record = {"bench": "gpu_check", "gpu": env.get("gpu") or smi[0].strip() or "unknown",
          "driver": (smi[-1].strip() if len(smi) == 2 else None) or text("driver.txt").strip() or None,
          "torch": env.get("torch"), "torch_cuda": env.get("torch_cuda"), "cuda_available": env.get("cuda_available"),
          "taichi_arch": env.get("taichi_arch"), "taichi_error": env.get("taichi_error"), "steps": steps}
rows = []      # (check, ok, detail)
rows.append(("torch sees the GPU", bool(env.get("cuda_available")),
             f"torch {env.get('torch')} built for CUDA {env.get('torch_cuda')}; driver {record['driver']}"))
rows.append(("Taichi runs on cuda", env.get("taichi_arch") == "cuda",
             env.get("taichi_arch") or (env.get("taichi_error") or "no answer")[:110]))
tests = {"tests": 0, "failures": 0, "errors": 0, "skipped": 0}
try:
    root = ET.fromstring(text("gpu_tests.xml"))
    for suite in ([root] if root.tag == "testsuite" else root.iter("testsuite")):
        for k in tests:
            tests[k] += int(suite.get(k, 0))
except ET.ParseError:
    pass
record["gpu_tests"] = tests
ran = tests["tests"] - tests["skipped"]
rows.append(("pytest -m gpu (a skip fails)",
             steps.get("gpu_tests", {}).get("rc") == 0 and tests["tests"] > 0 and tests["skipped"] == 0
             and not tests["failures"] and not tests["errors"],
             f"{ran - tests['failures'] - tests['errors']} passed, {tests['failures'] + tests['errors']} failed, "
             f"{tests['skipped']} skipped of {tests['tests']}"))
final = last_json("train_resume.log") or {}
rows.append(("train tiny on cuda, then --resume", steps.get("train", {}).get("rc") == 0
             and steps.get("train_resume", {}).get("rc") == 0 and final.get("epochs") == 2,
             f"epochs {final.get('epochs')}, validation deconflicted {final.get('deconflicted_pct')} %"))
sim, ipc, train = last_json("bench_sim.log"), last_json("bench_ipc.log"), last_json("bench_train.log")
on_gpu = lambda r: bool(r) and r.get("backend") == "cuda" and r.get("taichi_arch") == "cuda"  # noqa: E731
if sim:
    record["sim_decisions_per_s"] = {str(r["batch"]): r["decisions_per_s_median"] for r in sim["results"]}
    record["sim_step_only_decisions_per_s"] = {str(r["batch"]): r["step_only_decisions_per_s_median"]
                                               for r in sim["results"]}
# step + masked reset, and (in brackets) the step kernel alone: a wide gap means rows with long
# approach flights in the reset kernel hold the others up
rows.append(("bench_sim --arch cuda", on_gpu(sim), "; ".join(
    f"B={int(b):,}: {v / 1e6:,.0f} M/s ({record['sim_step_only_decisions_per_s'][b] / 1e6:,.0f})"
    for b, v in record.get("sim_decisions_per_s", {}).items()) or "no record"))
if ipc:
    record["ipc"] = {"latency_us": ipc.get("latency_us"),
                     "remote_vs_inprocess": {str(r["batch"]): r.get("ratio") for r in ipc.get("throughput", [])}}
rows.append(("bench_ipc --arch cuda", on_gpu(ipc), "; ".join(
    f"B={int(b):,}: remote/in-process {v:.2f}" for b, v in record.get("ipc", {}).get("remote_vs_inprocess", {}).items()
    if v is not None) or "no record"))
if train:
    record["train"] = {"update_ms": train.get("update_ms"),
                       "collector_frames_per_s": train.get("collector_frames_per_s")}
rows.append(("bench_train --device cuda", on_gpu(train), (
    f"fused update {train['update_ms']['fused']:.3f} ms, TorchRL {train['update_ms']['torchrl']:.3f} ms, "
    f"collector {train['collector_frames_per_s'] / 1e6:.2f} M frames/s") if train else "no record"))
record["ok"] = all(ok for _, ok, _ in rows)
goal = record.get("sim_decisions_per_s", {}).get("1048576")
record["goal_1G_decisions_per_s_at_1M"] = None if goal is None else goal >= 1e9

print()
print(f"fe3lite GPU check on {record['gpu']} (logs: {d})")
print(f"| {'check':<34} | {'result':<6} | {'detail':<90} |")
print(f"|{'-' * 36}|{'-' * 8}|{'-' * 92}|")
for name, ok, detail in rows:
    print(f"| {name:<34} | {'ok' if ok else 'FAILED':<6} | {detail:<90} |")
if goal is not None:
    print(f"goal of >= 1 G decision-steps/s at B = 1,048,576: {'met' if goal >= 1e9 else 'not met'} "
          f"({goal / 1e9:.2f} G/s)")
print(json.dumps(record))
raise SystemExit(0 if record["ok"] else 1)
EOF
