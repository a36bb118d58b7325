#!/usr/bin/env python3
"""Long-stream tracking check of the shipped service, as a user runs it.

    pip install grpcio==1.86.0 grpcio-tools==1.85.4
    cargo build --release --bin gantrack-serve
    python3 examples/python/long_streams.py --serve target/release/gantrack-serve \\
        --markdown docs/results/tracking-service.md

Streams 1,800-step Lotka-Volterra scenes over gRPC to gantrack-serve, one Track stream per
scene, with DEFAULT options: the scene names no model (the server's default) and gives only
the sensor's `measurement_std` (no process noise, no particle count, no initial history: the
scene collects its first window from the measurements). Scenes are drawn in three ranges of
orbit size (the Lotka-Volterra conserved quantity above its minimum, as the tracking-defaults
study draws them; parameters U[3, 5] as in training), measured every step with absolute
Gaussian noise.

Per range and 300-step block, pooled over the scenes: RMSE of the posterior mean against the
raw measurements' RMSE (both per component, over the same tracked steps), the share of steps
whose estimate is further from the truth than the raw measurement (Euclidean), the smallest
effective sample size, the largest error, and the share of the truth inside the Gaussian 90 %
interval of each marginal (mean +- 1.645 sd of the returned covariance). Measurements rejected
by the outlier gate on clean data are counted too.

The outlier case: twin streams of the first --outlier-scenes scenes of each range with the same
seed, one of them getting a 20-sigma measurement (+20 sigma on both populations) at
step 600 and a (1e6, 1e6) measurement at step 900, the other an empty measurement at both. It
reports whether each outlier was rejected, the largest difference between the twins' estimates
afterwards (0 = the rejected outlier left the filter exactly as no measurement would), and the
error 17 steps after the 20-sigma outlier.

--serve BINARY starts the server itself (from the repository root, so it serves models/, with
its defaults; only the listening addresses are set) and stops it at the end; without it the
script uses the server at --target. Exits with status 1 if any block's RMSE is not below the
raw measurements' or an outlier was accepted, so it can serve as a check.
"""

import argparse
import json
import math
import os
import random
import socket
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
ROOT = os.path.normpath(os.path.join(HERE, "..", ".."))
sys.path.insert(0, HERE)
from client import generate_stubs  # noqa: E402  (the same stub generation as the example client)

RANGES = [(0.1, 1.0), (1.0, 3.0), (3.0, 6.0)]
BLOCK = 300
OUTLIER_STEPS = (600, 900)
AFTER = 17
Z90 = 1.6448536269514722


class LvSystem:
    """x' = ax - bxy, y' = cxy - dy, sampled every rk4_step * subsample like the training data."""

    def __init__(self, a, b, c, d, rk4_step=0.01, subsample=5, process_noise=0.0):
        self.a, self.b, self.c, self.d = a, b, c, d
        self.h, self.subsample, self.sigma = rk4_step, subsample, process_noise

    def rhs(self, s):
        x, y = s
        return (self.a * x - self.b * x * y, self.c * x * y - self.d * y)

    def invariant(self, s):
        x, y = s
        return self.c * x - self.d * math.log(x) + self.b * y - self.a * math.log(y)

    def orbit_size(self, s):
        return self.invariant(s) - self.invariant((self.d / self.c, self.a / self.b))

    def advance(self, s, rng):
        h = self.h
        for _ in range(self.subsample):
            k1 = self.rhs(s)
            k2 = self.rhs((s[0] + 0.5 * h * k1[0], s[1] + 0.5 * h * k1[1]))
            k3 = self.rhs((s[0] + 0.5 * h * k2[0], s[1] + 0.5 * h * k2[1]))
            k4 = self.rhs((s[0] + h * k3[0], s[1] + h * k3[1]))
            s = (s[0] + h / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
                 s[1] + h / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]))
            if self.sigma > 0:
                s = tuple(v * math.exp(self.sigma * math.sqrt(h) * rng.gauss(0, 1) - 0.5 * self.sigma ** 2 * h)
                          for v in s)
        return s


def draw_scene(size_range, steps, noise, process_noise, rng):
    """A scene whose start has its orbit size in size_range: truth and measurements."""
    while True:
        system = LvSystem(*(rng.uniform(3.0, 5.0) for _ in range(4)), process_noise=process_noise)
        s = (rng.uniform(0.2, 6.0), rng.uniform(0.2, 6.0))
        if size_range[0] <= system.orbit_size(s) < size_range[1]:
            break
    truth = [s]
    while len(truth) < steps:
        truth.append(system.advance(truth[-1], rng))
    measurements = [(x + rng.gauss(0, noise), y + rng.gauss(0, noise)) for x, y in truth]
    return truth, measurements


def stream(stub, pb, scene_id, measurements, time_step, noise, seed=None, metadata=None, model_id=""):
    """One Track stream with default options; returns one estimate per measurement.

    A measurement of None is sent as an empty measurement (a prediction step). A non-empty
    model_id names the scene's model (the only option besides measurement_std)."""

    def requests():
        for k, z in enumerate(measurements):
            agents = [] if z is None else [pb.AgentObservation(agent_id="prey", values=[z[0]]),
                                           pb.AgentObservation(agent_id="predator", values=[z[1]])]
            first = k == 0
            options = pb.SceneOptions(measurement_std=[noise], model=model_id)
            if seed is not None:
                options.seed = seed
            yield pb.TrackRequest(scene_id=scene_id if first else "", options=options if first else None,
                                  measurement=pb.Measurement(timestamp=round(k * time_step, 10), agents=agents))

    estimates = []
    for response in stub.Track(requests(), metadata=metadata):
        if response.HasField("error"):
            raise SystemExit(f"{scene_id}: error {response.error.code} {response.error.field}: "
                             f"{response.error.message}")
        estimates.append(response.estimate)
    stub.CloseScene(pb.CloseSceneRequest(scene_id=scene_id), metadata=metadata)
    if len(estimates) != len(measurements):
        raise SystemExit(f"{scene_id}: {len(estimates)} answers to {len(measurements)} measurements")
    return estimates


class Block:
    """Pooled figures of one 300-step block."""

    def __init__(self):
        self.sq = self.raw_sq = 0.0
        self.values = self.steps = self.worse = self.inside = self.rejected = 0
        self.min_ess = math.inf
        self.max_error = 0.0
        self.scene_worse = 0  # scenes whose own block RMSE is not below their raw RMSE

    def add(self, estimate, truth, z):
        err = [estimate.mean[a] - truth[a] for a in range(2)]
        raw = [z[a] - truth[a] for a in range(2)]
        self.sq += err[0] ** 2 + err[1] ** 2
        self.raw_sq += raw[0] ** 2 + raw[1] ** 2
        self.values += 2
        self.steps += 1
        e, r = math.hypot(*err), math.hypot(*raw)
        self.worse += e > r
        self.max_error = max(self.max_error, e)
        self.min_ess = min(self.min_ess, estimate.effective_sample_size)
        for a in range(2):
            sd = math.sqrt(max(estimate.covariance[a * 3], 0.0))
            self.inside += abs(err[a]) <= Z90 * sd
        self.rejected += estimate.measurement_rejected

    def merge(self, other):
        for name in ("sq", "raw_sq", "values", "steps", "worse", "inside", "rejected"):
            setattr(self, name, getattr(self, name) + getattr(other, name))
        self.min_ess = min(self.min_ess, other.min_ess)
        self.max_error = max(self.max_error, other.max_error)
        other_rmse = math.sqrt(other.sq / other.values)
        self.scene_worse += other_rmse >= math.sqrt(other.raw_sq / other.values)

    def summary(self):
        return {
            "steps": self.steps,
            "rmse": math.sqrt(self.sq / self.values),
            "raw_rmse": math.sqrt(self.raw_sq / self.values),
            "worse_than_raw": self.worse / self.steps,
            "min_ess": self.min_ess,
            "max_error": self.max_error,
            "coverage90": self.inside / self.values,
            "rejected": self.rejected,
            "scenes_not_below_raw": self.scene_worse,
        }


def long_scenes(stub, pb, model, args, rng, metadata):
    """Every range's scenes: pooled block figures."""
    results = []
    blocks_per_scene = math.ceil(args.steps / BLOCK)
    for r, size_range in enumerate(RANGES):
        pooled = [Block() for _ in range(blocks_per_scene)]
        overall = Block()
        scenes = []
        for i in range(args.scenes):
            truth, z = draw_scene(size_range, args.steps, args.noise, args.truth_process_noise, rng)
            scenes.append((truth, z))
            t0 = time.time()
            estimates = stream(stub, pb, f"long-{r}-{i}", z, model.time_step, args.noise, metadata=metadata,
                               model_id=args.model)
            own = [Block() for _ in range(blocks_per_scene)]
            whole = Block()
            for k, e in enumerate(estimates):
                if k < model.history_len:
                    if e.tracking != (k + 1 == model.history_len):
                        raise SystemExit(f"scene {r}-{i}: step {k} tracking = {e.tracking}")
                    if not e.tracking:
                        continue
                own[k // BLOCK].add(e, truth[k], z[k])
                whole.add(e, truth[k], z[k])
            for p, o in zip(pooled, own):
                p.merge(o)
            overall.merge(whole)
            print(f"range {size_range} scene {i}: RMSE {math.sqrt(whole.sq / whole.values):.4f} "
                  f"(raw {math.sqrt(whole.raw_sq / whole.values):.4f}), min ESS {whole.min_ess:.1f}, "
                  f"{time.time() - t0:.1f} s", file=sys.stderr, flush=True)
        results.append({"range": size_range, "blocks": [b.summary() for b in pooled], "all": overall.summary(),
                        "scenes": scenes})
    return results


def same_estimate(a, b):
    """Largest absolute difference of the two estimates' means and covariances."""
    pairs = list(zip(a.mean, b.mean)) + list(zip(a.covariance, b.covariance))
    diff = max(abs(x - y) for x, y in pairs)
    return max(diff, abs(a.effective_sample_size - b.effective_sample_size))


def outliers(stub, pb, model, args, scenes, metadata):
    """Twin streams: the outliers against empty measurements."""
    cases = []
    last = max(OUTLIER_STEPS) + AFTER + 1
    for r, (size_range, range_scenes) in enumerate(scenes):
        for i, (truth, z) in enumerate(range_scenes[:args.outlier_scenes]):
            wild = list(z[:last])
            quiet = list(z[:last])
            k20, k6 = OUTLIER_STEPS
            # Both populations 20 sigma too high (too low could be negative, which the service refuses).
            wild[k20] = (truth[k20][0] + 20 * args.noise, truth[k20][1] + 20 * args.noise)
            wild[k6] = (1e6, 1e6)
            quiet[k20] = quiet[k6] = None
            seed = 1000 * r + i + 1
            a = stream(stub, pb, f"outlier-{r}-{i}", wild, model.time_step, args.noise, seed, metadata, args.model)
            b = stream(stub, pb, f"twin-{r}-{i}", quiet, model.time_step, args.noise, seed, metadata, args.model)
            before = max(same_estimate(a[k], b[k]) for k in range(k20))
            after = max(same_estimate(a[k], b[k]) for k in range(k20, last))
            k = k20 + AFTER
            err = math.hypot(a[k].mean[0] - truth[k][0], a[k].mean[1] - truth[k][1])
            raw = math.hypot(z[k][0] - truth[k][0], z[k][1] - truth[k][1])
            cases.append({
                "range": size_range, "scene": i,
                "rejected_20_sigma": a[k20].measurement_rejected, "reason_20_sigma": a[k20].rejection_reason,
                "rejected_1e6": a[k6].measurement_rejected, "reason_1e6": a[k6].rejection_reason,
                "twin_difference_before": before, "twin_difference_after": after,
                "error_17_after": err, "raw_error_17_after": raw,
                "error_at_outlier": math.hypot(a[k20].mean[0] - truth[k20][0], a[k20].mean[1] - truth[k20][1]),
            })
            print(f"outlier {size_range} scene {i}: rejected {a[k20].measurement_rejected}/"
                  f"{a[k6].measurement_rejected}, twin difference {after:.3g}, error +{AFTER} {err:.4f}",
                  file=sys.stderr, flush=True)
    return cases


def render(report, args, command, figure_dir):
    """The markdown page."""
    lines = [
        "# Tracking through the service with default options",
        "",
        f"Generated by `{command}` ({report['seconds']:.0f} s). Do not edit by hand; rerun the command.",
        "",
        f"Server: `gantrack-serve` (crate {report['server']}), "
        + (f"model `{report['model']}`" if args.model else f"default model `{report['model']}`")
        + f" (history {report['history_len']} steps, time step {report['time_step']}). Every scene is one gRPC Track "
        f"stream whose options give only `measurement_std: [{args.noise}]`"
        + (f" and the model id `{args.model}`" if args.model else "")
        + (": no process noise, no " if args.model else ": no model, no process noise, no ")
        + f"particle count, no initial history (the scene collects its first {report['history_len']} measurements "
        "as its window). What the filter uses then comes from the model's card and the server's defaults.",
        "",
        f"Scenes: {args.scenes} per range of orbit size `ΔV = V(x, y) - V(d/c, a/b)` "
        f"(`V = c x - d ln x + b y - a ln y`), {args.steps} steps each, parameters U[3, 5], the "
        + ("deterministic system" if args.truth_process_noise == 0 else
           f"stochastic system (multiplicative process noise {args.truth_process_noise})")
        + f", measured every step with absolute Gaussian noise {args.noise} on both populations "
        f"(client seed {args.seed}).",
        "",
        "Per range and 300-step block, pooled over the scenes (block 0 starts at the first tracked step): RMSE of "
        "the posterior mean and of the raw measurements (per component, same steps), their ratio, the share of "
        "steps whose estimate is further from the truth than the raw measurement (Euclidean), the smallest "
        "effective sample size (of the particle count), the largest Euclidean error, the share of the truth inside "
        "the Gaussian 90 % interval of each marginal (mean ± 1.645 sd of the returned covariance; target 85-95 %), "
        "measurements the outlier gate rejected on these clean streams, and the scenes whose own block RMSE was "
        "not below their raw measurements'.",
        "",
    ]
    for r in report["ranges"]:
        lo, hi = r["range"]
        lines += [f"## Orbit size {lo}-{hi}", "",
                  "| block | steps | RMSE | raw RMSE | ratio | worse than raw | min ESS | max error | 90 % coverage "
                  "| rejected | scenes not below raw |",
                  "|---|---|---|---|---|---|---|---|---|---|---|"]
        rows = [(f"{b * BLOCK}-{min((b + 1) * BLOCK, args.steps) - 1}", s) for b, s in enumerate(r["blocks"])]
        rows.append(("all", r["all"]))
        for name, s in rows:
            lines.append(
                f"| {name} | {s['steps']} | {s['rmse']:.4f} | {s['raw_rmse']:.4f} | {s['rmse'] / s['raw_rmse']:.2f} "
                f"| {100 * s['worse_than_raw']:.1f} % | {s['min_ess']:.1f} | {s['max_error']:.3f} "
                f"| {100 * s['coverage90']:.1f} % | {s['rejected']} | {s['scenes_not_below_raw']} of {args.scenes} |")
        lines.append("")
    lines += [f"![RMSE per block]({figure_dir}/rmse-by-block.svg)", "",
              f"![Coverage per block]({figure_dir}/coverage-by-block.svg)", ""]
    cases = report["outliers"]
    lines += ["## Outliers", "",
              f"Twin streams of the first {args.outlier_scenes} scenes of each range, both with the same scene seed: "
              f"one gets a 20-sigma measurement (truth + {20 * args.noise:g} on both populations) at step {OUTLIER_STEPS[0]} and (1e6, 1e6) at step {OUTLIER_STEPS[1]}, the other an empty "
              "measurement at both steps. Twin difference: the largest absolute difference of the two streams' "
              "means, covariances and ESS from the first outlier on (0 = bit-identical).", "",
              "| orbit size | scene | 20σ rejected | 1e6 rejected | twin difference | error at the outlier "
              f"| error {AFTER} steps later | raw error {AFTER} steps later |",
              "|---|---|---|---|---|---|---|---|"]
    for c in cases:
        lo, hi = c["range"]
        lines.append(f"| {lo}-{hi} | {c['scene']} | {'yes' if c['rejected_20_sigma'] else 'NO'} "
                     f"| {'yes' if c['rejected_1e6'] else 'NO'} | {c['twin_difference_after']:.3g} "
                     f"| {c['error_at_outlier']:.4f} | {c['error_17_after']:.4f} | {c['raw_error_17_after']:.4f} |")
    if cases:
        lines += ["", f"Reason given for the 20-sigma measurement: \"{cases[0]['reason_20_sigma']}\".", ""]
    lines += ["## Verdict", ""] + [f"- {v}" for v in report["verdict"]] + [""]
    if args.note:
        lines += ["## Notes", ""] + [f"- {n}" for n in args.note] + [""]
    return "\n".join(lines)


def verdict(report):
    """Plain statements of what the run shows against the issue's targets."""
    out = []
    below = all(b["rmse"] < b["raw_rmse"] for r in report["ranges"] for b in r["blocks"])
    worst = max((b["rmse"] / b["raw_rmse"], tuple(r["range"]), i)
                for r in report["ranges"] for i, b in enumerate(r["blocks"]))
    out.append(("Every" if below else "NOT every") + " pooled 300-step block's RMSE is below the raw "
               f"measurements' (largest ratio {worst[0]:.2f}, orbit size {worst[1][0]}-{worst[1][1]}, block {worst[2]}).")
    cov = [b["coverage90"] for r in report["ranges"] for b in r["blocks"]]
    inside = sum(0.85 <= c <= 0.95 for c in cov)
    out.append(f"90 % coverage per block {100 * min(cov):.1f}-{100 * max(cov):.1f} %; {inside} of {len(cov)} blocks "
               "inside the 85-95 % target.")
    worse = sum(r["all"]["scenes_not_below_raw"] for r in report["ranges"])
    out.append(f"Scenes whose whole-stream RMSE is not below their raw measurements': {worse} of "
               f"{report['scenes_per_range'] * len(report['ranges'])}.")
    cases = report["outliers"]
    if cases:
        rejected = sum(c["rejected_20_sigma"] and c["rejected_1e6"] for c in cases)
        identical = sum(c["twin_difference_after"] == 0 for c in cases)
        out.append(f"Outliers rejected in {rejected} of {len(cases)} twin pairs (both); the filter identical to its "
                   f"twin after them in {identical} of {len(cases)}.")
    out.append("Not measured here: the oracle filter (the issue's 1.5x target; `gantrack-train "
               "tracking-defaults-study` runs it in process) and the coverage of prediction bands.")
    return below and all(c["rejected_20_sigma"] and c["rejected_1e6"] for c in cases), out


def svg_lines(path, title, ylabel, series, blocks, ymax, reference=None):
    """A small line chart: one line per series over the blocks (hand-written SVG, no plotting library)."""
    w, h, left, right, top, bottom = 640, 360, 70, 170, 40, 50
    pw, ph = w - left - right, h - top - bottom
    colors = ["#1f77b4", "#ff7f0e", "#2ca02c", "#d62728", "#9467bd", "#8c564b"]

    def x(i):
        return left + (pw * i / max(blocks - 1, 1))

    def y(v):
        return top + ph * (1 - min(v, ymax) / ymax)

    parts = [f'<svg xmlns="http://www.w3.org/2000/svg" width="{w}" height="{h}" font-family="sans-serif" '
             'font-size="12">', f'<rect width="{w}" height="{h}" fill="white"/>',
             f'<text x="{left}" y="22" font-size="14">{title}</text>',
             f'<line x1="{left}" y1="{top + ph}" x2="{left + pw}" y2="{top + ph}" stroke="black"/>',
             f'<line x1="{left}" y1="{top}" x2="{left}" y2="{top + ph}" stroke="black"/>',
             f'<text x="{left + pw / 2}" y="{h - 12}" text-anchor="middle">300-step block</text>',
             f'<text x="16" y="{top + ph / 2}" transform="rotate(-90 16 {top + ph / 2})" '
             f'text-anchor="middle">{ylabel}</text>']
    for t in range(5):
        v = ymax * t / 4
        parts.append(f'<text x="{left - 6}" y="{y(v) + 4}" text-anchor="end">{v:.3g}</text>')
        parts.append(f'<line x1="{left}" y1="{y(v)}" x2="{left + pw}" y2="{y(v)}" stroke="#ddd"/>')
    for i in range(blocks):
        parts.append(f'<text x="{x(i)}" y="{top + ph + 16}" text-anchor="middle">{i}</text>')
    if reference is not None:
        for v in reference:
            parts.append(f'<line x1="{left}" y1="{y(v)}" x2="{left + pw}" y2="{y(v)}" stroke="#999" '
                         'stroke-dasharray="4 3"/>')
    for j, (name, values, dashed) in enumerate(series):
        color = colors[(j // 2 if dashed is not None else j) % len(colors)]
        points = " ".join(f"{x(i):.1f},{y(v):.1f}" for i, v in enumerate(values))
        dash = ' stroke-dasharray="6 4"' if dashed else ""
        parts.append(f'<polyline points="{points}" fill="none" stroke="{color}" stroke-width="2"{dash}/>')
        ly = top + 14 + 18 * j
        parts.append(f'<line x1="{left + pw + 10}" y1="{ly - 4}" x2="{left + pw + 30}" y2="{ly - 4}" '
                     f'stroke="{color}" stroke-width="2"{dash}/>')
        parts.append(f'<text x="{left + pw + 34}" y="{ly}">{name}</text>')
    parts.append("</svg>")
    with open(path, "w") as f:
        f.write("\n".join(parts) + "\n")


def figures(report, directory):
    os.makedirs(directory, exist_ok=True)
    blocks = len(report["ranges"][0]["blocks"])
    series = []
    for r in report["ranges"]:
        lo, hi = r["range"]
        series.append((f"ΔV {lo}-{hi}", [b["rmse"] for b in r["blocks"]], False))
        series.append((f"raw {lo}-{hi}", [b["raw_rmse"] for b in r["blocks"]], True))
    ymax = 1.2 * max(v for _, values, _ in series for v in values)
    svg_lines(os.path.join(directory, "rmse-by-block.svg"), "RMSE per block: estimate (solid) and raw (dashed)",
              "RMSE", series, blocks, ymax)
    cov = [(f"ΔV {r['range'][0]}-{r['range'][1]}", [b["coverage90"] for b in r["blocks"]], None)
           for r in report["ranges"]]
    svg_lines(os.path.join(directory, "coverage-by-block.svg"), "Gaussian 90 % coverage per block (85-95 % dashed)",
              "coverage", cov, blocks, 1.0, reference=[0.85, 0.95])


def wait_for_model(grpc, stub, pb, metadata, model_id="", timeout=120):
    """The model (empty id: the default), once the server has loaded its models (UNAVAILABLE until then)."""
    deadline = time.time() + timeout
    while True:
        try:
            return stub.GetModel(pb.GetModelRequest(model=model_id), metadata=metadata)
        except grpc.RpcError as e:
            if e.code() != grpc.StatusCode.UNAVAILABLE or time.time() > deadline:
                raise
            time.sleep(0.5)


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--target", default="127.0.0.1:50051", help="gRPC address of a running gantrack-serve")
    parser.add_argument("--serve", default=None, help="start this gantrack-serve binary (default options)")
    parser.add_argument("--token", default=os.environ.get("GANTRACK_AUTH_TOKEN"), help="bearer token, if needed")
    parser.add_argument("--model", default="", help="the scenes' model id (default: none, the server's default model)")
    parser.add_argument("--scenes", type=int, default=20, help="scenes per orbit-size range")
    parser.add_argument("--steps", type=int, default=1800, help="steps per scene")
    parser.add_argument("--noise", type=float, default=0.05, help="measurement noise (absolute std)")
    parser.add_argument("--truth-process-noise", type=float, default=0.0,
                        help="multiplicative process noise of the simulated truth (0 = deterministic)")
    parser.add_argument("--outlier-scenes", type=int, default=5, help="twin outlier pairs per range")
    parser.add_argument("--seed", type=int, default=15, help="client seed (scenes and measurement noise)")
    parser.add_argument("--json", default=None, help="write the figures as JSON here")
    parser.add_argument("--markdown", default=None, help="write the page here (figures beside it)")
    parser.add_argument("--note", action="append", default=[], help="a line for the page's notes (repeatable)")
    parser.add_argument("--from-json", default=None,
                        help="render --markdown from a --json file of an earlier run instead of streaming")
    args = parser.parse_args()
    if args.steps <= max(OUTLIER_STEPS) + AFTER + 1 and args.outlier_scenes > 0:
        parser.error(f"--steps must exceed {max(OUTLIER_STEPS) + AFTER + 1} for the outlier case")

    if args.from_json:
        with open(args.from_json) as f:
            report = json.load(f)
        write_outputs(report, args)
        return
    generate_stubs(tempfile.mkdtemp(prefix="gantrack-stubs-"))
    import grpc
    from gantrack.v1 import gantrack_pb2 as pb
    from gantrack.v1 import gantrack_pb2_grpc as rpc

    server = None
    target = args.target
    if args.serve:
        target = f"127.0.0.1:{free_port()}"
        server = subprocess.Popen([os.path.abspath(args.serve), "--grpc-addr", target,
                                   "--http-addr", f"127.0.0.1:{free_port()}"], cwd=ROOT,
                                  stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        metadata = [("authorization", "Bearer " + args.token)] if args.token else None
        channel = grpc.insecure_channel(target, options=[("grpc.max_receive_message_length", 64 << 20)])
        grpc.channel_ready_future(channel).result(timeout=60)
        stub = rpc.PredictionServiceStub(channel)
        model = wait_for_model(grpc, stub, pb, metadata, args.model)
        rng = random.Random(args.seed)
        t0 = time.time()
        ranges = long_scenes(stub, pb, model, args, rng, metadata)
        cases = outliers(stub, pb, model, args, [(r["range"], r["scenes"]) for r in ranges], metadata)
    finally:
        if server is not None:
            server.terminate()
            server.wait(timeout=30)
    for r in ranges:
        del r["scenes"]
    report = {"model": model.id, "server": model.crate_version,
              "history_len": model.history_len, "time_step": model.time_step,
              "seconds": time.time() - t0, "ranges": ranges, "outliers": cases, "scenes_per_range": args.scenes}
    write_outputs(report, args)


def write_outputs(report, args):
    """Verdict, JSON and page; exits 1 when a block is not below raw or an outlier was accepted."""
    ok, report["verdict"] = verdict(report)
    for line in report["verdict"]:
        print(line)
    if args.json:
        with open(args.json, "w") as f:
            json.dump(report, f, indent=1)
    if args.markdown:
        command = "python3 examples/python/long_streams.py --serve target/release/gantrack-serve" + "".join(
            f" --{name.replace('_', '-')} {getattr(args, name)}" for name in
            ("scenes", "steps", "noise", "truth_process_noise", "outlier_scenes", "seed")) + (
            f" --model {args.model}" if args.model else "") + f" --markdown {args.markdown}"
        figure_dir = os.path.splitext(os.path.basename(args.markdown))[0]
        figures(report, os.path.join(os.path.dirname(args.markdown), figure_dir))
        with open(args.markdown, "w") as f:
            f.write(render(report, args, command, figure_dir))
    sys.exit(0 if ok else 1)


if __name__ == "__main__":
    main()
