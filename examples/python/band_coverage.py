#!/usr/bin/env python3
"""User-level check of gantrack-serve's predictive bands (issue 15).

Starts nothing: run the shipped binary first, with its default settings:

    cargo run --release --bin gantrack-serve          # serves models/
    python3 examples/python/band_coverage.py --http http://127.0.0.1:8080

For every Lotka-Volterra model the server lists it draws --systems systems the
way the models' training data is drawn (parameters a, b, c, d and the current
state uniform in the card's ranges, the history integrated backwards with
RK4; the ranges are read from the card in --models-dir), sends each exact history to POST /v1/predict with the DEFAULT options
(only `horizon` is set, so that the bands can be scored up to --horizon steps;
the quantiles are the server's default 0.05 / 0.5 / 0.95), once as served and
once with `"uncalibrated": true`, and counts how often the 5-95 % band held
the true future (nominal 90 %), per agent and step. For a model trained on the
stochastic system (process_noise > 0 in its card) the truth is scored twice:
the exact continuation (the issue's case) and a continuation of the model's
own stochastic system (multiplicative noise, as in training).

Only the standard library is used (plain JSON over HTTP). The systems come
from Python's own random generator (--seed), independent of every seed the
calibration fit or the report use. Prints a markdown table and, with --json,
writes the typed result.
"""

import argparse
import json
import math
import os
import random
import sys
import urllib.error
import urllib.request


def rhs(p, s):
    a, b, c, d = p
    x, y = s
    return (a * x - b * x * y, c * x * y - d * y)


def rk4(p, s, h):
    k1 = rhs(p, s)
    k2 = rhs(p, (s[0] + 0.5 * h * k1[0], s[1] + 0.5 * h * k1[1]))
    k3 = rhs(p, (s[0] + 0.5 * h * k2[0], s[1] + 0.5 * h * k2[1]))
    k4 = rhs(p, (s[0] + h * k3[0], s[1] + h * k3[1]))
    return (s[0] + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
            s[1] + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]))


def advance(p, s, settings, h, rng=None):
    """One stored sample (subsample RK4 steps of size h); with rng, the
    multiplicative process noise of the stochastic system after each step."""
    sigma = settings["process_noise"]
    for _ in range(settings["subsample"]):
        s = rk4(p, s, h)
        if rng is not None and sigma > 0:
            dt = abs(h)
            s = tuple(v * math.exp(sigma * math.sqrt(dt) * rng.gauss(0, 1) - 0.5 * sigma * sigma * dt) for v in s)
    return s


def draw_system(settings, horizon, rng):
    """Parameters, the exact history (oldest first), the exact future and a
    future of the stochastic system from the same current state."""
    lo, hi = settings["param_low"], settings["param_high"]
    p = tuple(rng.uniform(lo, hi) for _ in range(4))
    s0 = (rng.uniform(settings["init_low"], settings["init_high"]),
          rng.uniform(settings["init_low"], settings["init_high"]))
    h = settings["rk4_step"]
    back = [s0]
    for _ in range(settings["history_len"] - 1):
        back.append(advance(p, back[-1], settings, -h))
    history = back[::-1]
    exact, noisy = [], []
    s = n = history[-1]
    for _ in range(horizon):
        s = advance(p, s, settings, h)
        n = advance(p, n, settings, h, rng)
        exact.append(s)
        noisy.append(n)
    return history, exact, noisy


def call(base, method, path, body=None, token=None):
    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = "Bearer " + token
    data = json.dumps(body).encode() if body is not None else None
    request = urllib.request.Request(base + path, data=data, method=method, headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=120) as response:
            return json.loads(response.read().decode())
    except urllib.error.HTTPError as e:
        raise SystemExit(f"HTTP {e.code} on {method} {path}: {e.read().decode()}")


def band(prediction, agent_index, horizon):
    """(lower, upper) of the 5-95 % band per step for one agent."""
    levels = {round(q["level"], 6): q["values"] for q in prediction["summary"][agent_index]["quantiles"]}
    if 0.05 not in levels or 0.95 not in levels:
        raise SystemExit(f"the default quantiles are not 0.05 / 0.95: {sorted(levels)}")
    return [(levels[0.05][t], levels[0.95][t]) for t in range(horizon)]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--http", default="http://127.0.0.1:8080", help="base URL of gantrack-serve's HTTP API")
    parser.add_argument("--token", default=None, help="bearer token, if the server needs one")
    parser.add_argument("--models-dir", default="models", help="the served models' directory (for the cards' ranges)")
    parser.add_argument("--systems", type=int, default=40, help="histories per model")
    parser.add_argument("--horizon", type=int, default=50, help="steps ahead (the only option sent)")
    parser.add_argument("--seed", type=int, default=20261218, help="seed of the drawn systems")
    parser.add_argument("--model", action="append", default=None, help="only this model id (repeatable; default all)")
    parser.add_argument("--json", default=None, help="write the result here")
    args = parser.parse_args()
    base = args.http.rstrip("/")

    models = call(base, "GET", "/v1/models", token=args.token)["models"]
    results = []
    for info in models:
        if info.get("system") != "lotka-volterra" or (args.model and info["id"] not in args.model):
            continue
        # The system's ranges are in the model's card (the API does not list them).
        with open(os.path.join(args.models_dir, info["id"], "card.json")) as f:
            settings = json.load(f)["system"]["settings"]
        if settings["history_len"] != info["history_len"]:
            raise SystemExit(f"{info['id']}: the card in {args.models_dir} is not the served model")
        rng = random.Random(f"{args.seed}-{info['id']}")
        truths = ["exact"] + (["own system"] if settings["process_noise"] > 0 else [])
        # covered[mode][truth][t] over both agents and all systems.
        covered = {m: {k: [0] * args.horizon for k in truths} for m in ("served", "uncalibrated")}
        total = 0
        calibrated_flags = set()
        for _ in range(args.systems):
            history, exact, noisy = draw_system(settings, args.horizon, rng)
            steps = [{"agents": [{"agent_id": "prey", "values": [x]}, {"agent_id": "predator", "values": [y]}]}
                     for x, y in history]
            for mode in ("served", "uncalibrated"):
                options = {"horizon": args.horizon}
                if mode == "uncalibrated":
                    options["uncalibrated"] = True
                body = {"model": info["id"], "history": steps, "options": options}
                prediction = call(base, "POST", "/v1/predict", body, args.token)["prediction"]
                if mode == "served":
                    calibrated_flags.add(bool(prediction.get("calibrated", False)))
                bands = [band(prediction, a, args.horizon) for a in range(2)]
                for name, future in (("exact", exact), ("own system", noisy)):
                    if name not in truths:
                        continue
                    for t in range(args.horizon):
                        for a in range(2):
                            lo, hi = bands[a][t]
                            covered[mode][name][t] += int(lo <= future[t][a] <= hi)
            total += 2
        results.append({"model": info["id"], "systems": args.systems, "horizon": args.horizon,
                        "served_calibrated": sorted(calibrated_flags), "truths": truths,
                        "per_step": {m: {k: [c / total for c in v] for k, v in d.items()} for m, d in covered.items()}})

    print(f"5-95 % band coverage of the truth (nominal 90 %), {args.systems} systems per model, "
          f"both agents, default options but horizon {args.horizon}; seed {args.seed}\n")
    print("| model | truth | raw (uncalibrated) all steps | raw min step | served all steps | served min step | "
          "served max step | served steps in 85-95 % |")
    print("|---|---|---:|---:|---:|---:|---:|---:|")
    for r in results:
        for truth in r["truths"]:
            raw = r["per_step"]["uncalibrated"][truth]
            served = r["per_step"]["served"][truth]
            inside = sum(1 for v in served if 0.85 <= v <= 0.95)
            flag = "" if r["served_calibrated"] == [True] else f" (calibrated: {r['served_calibrated']})"
            print(f"| {r['model']}{flag} | {truth} | {100 * sum(raw) / len(raw):.1f} | {100 * min(raw):.1f} | "
                  f"{100 * sum(served) / len(served):.1f} | {100 * min(served):.1f} | {100 * max(served):.1f} | "
                  f"{inside}/{len(served)} |")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"seed": args.seed, "results": results}, f, indent=1)
            f.write("\n")
    if not results:
        sys.exit("no Lotka-Volterra model is served")


if __name__ == "__main__":
    main()
