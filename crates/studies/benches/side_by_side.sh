#!/usr/bin/env bash
# Side-by-side speed comparison with the PyTorch reference, on the same machine
# in one go, one thread each: ../shared/peers/torch_ref/bench.py against
# gantrack's `cargo bench --bench core`. Both are run twice, alternating
# (torch, rust, torch, rust), so a change of machine load hits both; each
# case's figure is the mean of the two passes' medians.
#
# Usage:  VENV=/path/to/torch/venv crates/studies/benches/side_by_side.sh [REPS] [OUT_JSON]
# The venv is made as ../shared/peers/torch_ref/README.md says (PyPI only).
# Not part of CI: it needs the ~3 GB PyTorch install.
set -euo pipefail
# From the workspace root (the bench lives in crates/studies).
cd "$(dirname "$0")/../../.."
: "${VENV:?set VENV to the PyTorch virtual environment}"
REPS=${1:-40}
OUT=${2:-}
TORCH_REF=${TORCH_REF:-../shared/peers/torch_ref}
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT

cargo bench -p gantrack-studies --bench core --no-run 2>/dev/null
bin=$(ls -t target/release/deps/core-* | grep -v '\.d$' | head -n 1)

for pass in 1 2; do
  (cd "$TORCH_REF" && "$VENV/bin/python" bench.py --threads 1 --warmup 3 --reps "$REPS" --out "$tmp/torch$pass.json" >/dev/null)
  RAYON_NUM_THREADS=1 "$bin" --warmup 3 --reps "$REPS" --json "$tmp/rust$pass.json" >/dev/null
done

python3 - "$tmp" "$OUT" <<'PY'
import json, statistics, sys
tmp, out = sys.argv[1], sys.argv[2]
cases = ["train_step_plain", "train_step_consensus", "rollout_window", "rollout_carry",
         "rollout_window_b1", "rollout_carry_b1"]
# Wall-clock medians, and CPU-time medians (process CPU for torch, thread CPU
# for gantrack; both one thread), which are steadier on a shared machine.
torch, rust = {}, {}
for p in (1, 2):
    t = json.load(open(f"{tmp}/torch{p}.json"))
    for run in t["runs"]:
        for c in cases:
            torch.setdefault((c, run["size"]), []).append((run[c]["median_ms"], run[c]["cpu_median_ms"]))
    r = json.load(open(f"{tmp}/rust{p}.json"))
    for key, v in r.items():
        c, size = key.split("/")
        rust.setdefault((c, size), []).append((v["median_ms"], v["cpu_median_ms"]))
print(f"{'case':<24} {'size':<8} {'torch wall':>10} {'ours wall':>10} {'ratio':>6} {'torch cpu':>10} {'ours cpu':>9} {'ratio':>6}")
rows = []
for size in ("toy", "vehicle"):
    for c in cases:
        if (c, size) not in torch or (c, size) not in rust:
            continue
        tw = statistics.mean(v[0] for v in torch[(c, size)])
        tc = statistics.mean(v[1] for v in torch[(c, size)])
        rw = statistics.mean(v[0] for v in rust[(c, size)])
        rc = statistics.mean(v[1] for v in rust[(c, size)])
        rows.append({"case": c, "size": size, "torch_wall_ms": tw, "gantrack_wall_ms": rw, "wall_ratio": rw / tw,
                     "torch_cpu_ms": tc, "gantrack_cpu_ms": rc, "cpu_ratio": rc / tc})
        print(f"{c:<24} {size:<8} {tw:>10.2f} {rw:>10.2f} {rw / tw:>6.2f} {tc:>10.2f} {rc:>9.2f} {rc / tc:>6.2f}")
if out:
    json.dump(rows, open(out, "w"), indent=1)
    print("wrote", out)
PY
