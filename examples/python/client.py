#!/usr/bin/env python3
"""Example gantrack client in Python (grpcio + stubs generated from the proto).

    pip install grpcio==1.86.0 grpcio-tools==1.85.4
    cargo run --release --bin gantrack-serve          # in another terminal
    python3 examples/python/client.py --target 127.0.0.1:50051

It generates the Python stubs from proto/gantrack/v1/gantrack.proto (into a
temporary directory unless --stubs-dir is given), lists the models, makes a
one-off prediction from a simulated Lotka-Volterra history, and streams 30 noisy
measurements of the same system to a tracked scene, printing the tracking error.

With --http URL (e.g. http://127.0.0.1:8080) it does the same over the HTTP/JSON
API with the same protobuf messages: bodies written by json_format.MessageToJson
(lowerCamelCase names, 64-bit integers as strings) and answers read back by
json_format.Parse, which refuses unknown fields. --http-only skips gRPC.

With --detections it streams raw detections instead (needs the highway model):
a detection scene on a three-lane road, 8 s of a simulated convoy at 10 Hz with
0.3 m of noise on s and d, and prints the tracked lateral error against the raw
detections'. --detections-only skips everything else.
"""

import argparse
import math
import os
import random
import subprocess
import sys
import tempfile
import urllib.error
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))
PROTO_ROOT = os.path.join(HERE, "..", "..", "proto")


def generate_stubs(out_dir):
    """Compiles the proto with grpc_tools into out_dir and makes it importable."""
    os.makedirs(out_dir, exist_ok=True)
    subprocess.run(
        [sys.executable, "-m", "grpc_tools.protoc", "-I", PROTO_ROOT,
         "--python_out", out_dir, "--grpc_python_out", out_dir, "gantrack/v1/gantrack.proto"],
        check=True,
    )
    sys.path.insert(0, out_dir)


def lotka_volterra(start, steps, a=4.0, b=4.0, c=4.0, d=4.0, dt=0.01, substeps=5):
    """States of x' = ax - bxy, y' = cxy - dy every dt*substeps (RK4), like the training data."""

    def rhs(s):
        x, y = s
        return (a * x - b * x * y, c * x * y - d * y)

    states, s = [], start
    for _ in range(steps):
        for _ in range(substeps):
            k1 = rhs(s)
            k2 = rhs((s[0] + 0.5 * dt * k1[0], s[1] + 0.5 * dt * k1[1]))
            k3 = rhs((s[0] + 0.5 * dt * k2[0], s[1] + 0.5 * dt * k2[1]))
            k4 = rhs((s[0] + dt * k3[0], s[1] + dt * k3[1]))
            s = (s[0] + dt / 6 * (k1[0] + 2 * k2[0] + 2 * k3[0] + k4[0]),
                 s[1] + dt / 6 * (k1[1] + 2 * k2[1] + 2 * k3[1] + k4[1]))
        states.append(s)
    return states


def step_message(pb, s):
    """One history step of both agents."""
    return pb.HistoryStep(agents=[pb.AgentObservation(agent_id="prey", values=[s[0]]),
                                  pb.AgentObservation(agent_id="predator", values=[s[1]])])


def measurement_message(pb, t, s, rng):
    """A noisy measurement of both agents at time t."""
    return pb.Measurement(
        timestamp=t,
        agents=[pb.AgentObservation(agent_id="prey", values=[s[0] + rng.gauss(0, 0.05)]),
                pb.AgentObservation(agent_id="predator", values=[s[1] + rng.gauss(0, 0.05)])])


def over_http(base, token, pb, history, truth):
    """The prediction and the tracked scene over HTTP/JSON, in protobuf JSON."""
    from google.protobuf import json_format

    headers = {"Content-Type": "application/json"}
    if token:
        headers["Authorization"] = "Bearer " + token

    def call(method, path, message, answer):
        body = json_format.MessageToJson(message).encode() if message is not None else None
        request = urllib.request.Request(base + path, data=body, method=method, headers=headers)
        try:
            with urllib.request.urlopen(request, timeout=60) as response:
                text = response.read().decode()
        except urllib.error.HTTPError as e:
            raise SystemExit(f"HTTP {e.code} on {method} {path}: {e.read().decode()}")
        return json_format.Parse(text, answer())  # strict: an unknown field fails

    model = call("GET", "/v1/models/lotka-volterra", None, pb.ModelInfo)
    # 2^64 - 1: MessageToJson writes it as a string, as the mapping says for 64-bit integers.
    options = pb.PredictionOptions(horizon=10, num_samples=20, seed=2**64 - 1)
    prediction = call("POST", "/v1/predict", pb.PredictRequest(history=[step_message(pb, s) for s in history],
                                                               options=options), pb.PredictResponse).prediction
    print(f"http predict (MessageToJson): {len(prediction.samples)} samples, seed {prediction.seed}")

    rng = random.Random(1)
    call("POST", "/v1/scenes", pb.OpenSceneRequest(
        scene_id="python-http", options=pb.SceneOptions(initial_history=[step_message(pb, s) for s in history],
                                                        measurement_std=[0.05], seed=2**63 + 1)), pb.SceneInfo)
    errors = []
    for k, s in enumerate(truth):
        answer = call("POST", "/v1/scenes/python-http/measurements",
                      pb.TrackRequest(measurement=measurement_message(pb, (k + 1) * model.time_step, s, rng)),
                      pb.TrackResponse)
        mean = answer.estimate.mean
        errors.append(math.hypot(mean[0] - s[0], mean[1] - s[1]))
    print(f"http track (MessageToJson): {len(errors)} updates, mean error of the last 10 {sum(errors[-10:]) / 10:.3f}")
    call("DELETE", "/v1/scenes/python-http", None, pb.CloseSceneResponse)


def detection_stream(stub, pb, metadata, seconds=8.0, rate_hz=10.0, noise_m=0.3):
    """A convoy in the middle lane (lane centre d = 5.55 m) with a car in each side lane,
    streamed as raw detections; returns (tracked, raw) RMS lateral errors of the tracked cars."""
    rng = random.Random(1)
    stub.OpenDetectionScene(
        pb.OpenDetectionSceneRequest(
            scene_id="python-detections",
            options=pb.DetectionSceneOptions(lanes=pb.LaneGeometry(widths_m=[3.7, 3.7, 3.7]), seed=1),
        ),
        metadata=metadata,
    )
    cars = {"ego": (0.0, 5.55, 25.0), "lead": (30.0, 5.7, 24.0), "left": (5.0, 1.9, 26.0), "right": (-8.0, 9.1, 23.0)}
    tracked, raw = [], []
    steps = int(seconds * rate_hz)
    for k in range(steps + 1):
        t = k / rate_hz
        truth = {cid: (s0 + v * t, d + 0.2 * math.sin(0.5 * t + s0)) for cid, (s0, d, v) in cars.items()}
        seen = {cid: (s + rng.gauss(0, noise_m), d + rng.gauss(0, noise_m)) for cid, (s, d) in truth.items()}
        answer = stub.PushDetections(
            pb.PushDetectionsRequest(
                scene_id="python-detections",
                timestamp=t,
                detections=[pb.Detection(id=cid, s_m=s, d_m=d) for cid, (s, d) in seen.items()],
            ),
            metadata=metadata,
        )
        if answer.steps_processed == 0:
            continue
        for a in answer.answers:
            if a.tracking:
                tracked.append((a.state.d_m - truth[a.id][1]) ** 2)
                raw.append((seen[a.id][1] - truth[a.id][1]) ** 2)
    stub.CloseDetectionScene(pb.CloseDetectionSceneRequest(scene_id="python-detections"), metadata=metadata)
    rms = lambda v: math.sqrt(sum(v) / max(len(v), 1))
    return rms(tracked), rms(raw), len(tracked)


def main():
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--target", default="127.0.0.1:50051", help="gRPC address of gantrack-serve")
    parser.add_argument("--stubs-dir", default=None, help="where to generate the Python stubs")
    parser.add_argument("--token", default=os.environ.get("GANTRACK_AUTH_TOKEN"), help="bearer token, if the server needs one")
    parser.add_argument("--http", default=None, help="also use the HTTP/JSON API at this base URL")
    parser.add_argument("--http-only", action="store_true", help="with --http: skip the gRPC calls")
    parser.add_argument("--detections", action="store_true", help="also stream raw detections (highway model)")
    parser.add_argument("--detections-only", action="store_true", help="only the detection stream")
    args = parser.parse_args()

    generate_stubs(args.stubs_dir or tempfile.mkdtemp(prefix="gantrack-stubs-"))
    from gantrack.v1 import gantrack_pb2 as pb

    if args.http and args.http_only:
        # The shipped model's window: 10 states of history, then the truth.
        states = lotka_volterra((2.0, 1.5), 10 + 30)
        over_http(args.http.rstrip("/"), args.token, pb, states[:10], states[10:])
        return

    import grpc
    from gantrack.v1 import gantrack_pb2_grpc as rpc

    metadata = [("authorization", "Bearer " + args.token)] if args.token else None
    channel = grpc.insecure_channel(args.target)
    grpc.channel_ready_future(channel).result(timeout=30)
    if args.detections or args.detections_only:
        tracked, raw, n = detection_stream(rpc.DetectionServiceStub(channel), pb, metadata)
        print(f"detections: {n} tracked estimates, lateral RMSE tracked {tracked:.3f} m, raw {raw:.3f} m")
        if args.detections_only:
            return
    stub = rpc.PredictionServiceStub(channel)

    models = stub.ListModels(pb.ListModelsRequest(), metadata=metadata)
    print("models: " + ", ".join(m.id for m in models.models))
    model = stub.GetModel(pb.GetModelRequest(), metadata=metadata)
    history_len, time_step = model.history_len, model.time_step

    # A simulated system: the first history_len states are the history, the rest the truth.
    states = lotka_volterra((2.0, 1.5), history_len + 30)
    history, truth = states[:history_len], states[history_len:]

    def step(s):
        return step_message(pb, s)

    prediction = stub.Predict(
        pb.PredictRequest(history=[step(s) for s in history],
                          options=pb.PredictionOptions(horizon=10, num_samples=20, seed=1)),
        metadata=metadata,
    ).prediction
    prey = next(a for a in prediction.summary if a.agent_id == "prey")
    print(f"predict: {len(prediction.samples)} samples, prey mean after 10 steps {prey.mean[-1]:.3f} "
          f"(truth {truth[9][0]:.3f}), {len(prediction.representatives)} representatives")

    # Stream noisy measurements to a tracked scene that starts from the known history.
    rng = random.Random(0)

    def requests():
        for k, s in enumerate(truth):
            yield pb.TrackRequest(
                scene_id="python-example" if k == 0 else "",
                options=pb.SceneOptions(initial_history=[step(x) for x in history], measurement_std=[0.05])
                if k == 0 else None,
                measurement=measurement_message(pb, (k + 1) * time_step, s, rng),
            )

    errors = []
    for response, s in zip(stub.Track(requests(), metadata=metadata), truth):
        if response.HasField("error"):
            raise SystemExit(f"error: {response.error.code} {response.error.field}: {response.error.message}")
        mean = response.estimate.mean
        errors.append(math.hypot(mean[0] - s[0], mean[1] - s[1]))
    print(f"track: {len(errors)} updates, mean error of the last 10 {sum(errors[-10:]) / 10:.3f}")
    stub.CloseScene(pb.CloseSceneRequest(scene_id="python-example"), metadata=metadata)
    if args.http:
        over_http(args.http.rstrip("/"), args.token, pb, history, truth)


if __name__ == "__main__":
    main()
