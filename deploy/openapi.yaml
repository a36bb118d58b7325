openapi: 3.0.3
info:
  title: gantrack prediction service (HTTP/JSON)
  version: "1"
  description: |
    HTTP/JSON face of `gantrack-serve`. Bodies are the protobuf messages of
    `proto/gantrack/v1/gantrack.proto` in the canonical protobuf JSON mapping:
    requests take the proto field names listed here or their lowerCamelCase
    JSON names (`num_samples` or `numSamples`), 64-bit integers as strings or
    numbers, and a field a message does not have is a 400 naming it; absent
    fields take their defaults. Answers use the proto names, write every field
    (defaults included, absent messages as null) and 64-bit integers as strings.
    States are per agent, in the components order of
    `ModelInfo.agents[].components`; trajectory blocks `values` are row-major
    [horizon, d]. Every error is `{"error": {"code", "message", "field"}}` with
    the status of the README's table: 400 a bad request (field named), 401 no or
    a wrong token, 404 an unknown scene, model or route, 405 a route without
    this method (code UNIMPLEMENTED), 409 a taken scene id, 412 a failed
    reload or a diverged scene, 413 a body over --max-request-bytes, 414 a
    request target over 8 KiB, 415 a body that is not application/json, 429
    a server-wide capacity, 500 a bug, 503 not ready or shutting down.
    With `--auth-token`, every `/v1/*` route needs `Authorization: Bearer <token>`;
    `/healthz`, `/readyz` and `/metrics` stay open.
servers:
  - url: http://127.0.0.1:8080
security:
  - {}
  - bearer: []
paths:
  /v1/predict:
    post:
      summary: One-off prediction from a given history (no state kept)
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/PredictRequest" }
      responses:
        "200":
          description: Sampled futures with summary and representatives
          content:
            application/json:
              schema: { $ref: "#/components/schemas/PredictResponse" }
        "400": { $ref: "#/components/responses/Error" }
        "404": { $ref: "#/components/responses/Error" }
        "413": { $ref: "#/components/responses/Error" }
        "415": { $ref: "#/components/responses/Error" }
        "429": { $ref: "#/components/responses/Error" }
  /v1/scenes:
    post:
      summary: Open a tracked scene
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/OpenSceneRequest" }
      responses:
        "201":
          description: The new scene
          content:
            application/json:
              schema: { $ref: "#/components/schemas/SceneInfo" }
        "400": { $ref: "#/components/responses/Error" }
        "409": { $ref: "#/components/responses/Error" }
        "413": { $ref: "#/components/responses/Error" }
        "415": { $ref: "#/components/responses/Error" }
        "429": { $ref: "#/components/responses/Error" }
    get:
      summary: List open scenes (without estimates)
      responses:
        "200":
          description: Scenes
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ListScenesResponse" }
  /v1/scenes/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string, pattern: "^[A-Za-z0-9._:-]{1,128}$" } }
    get:
      summary: Inspect a scene (options, counters, latest estimate)
      responses:
        "200":
          description: The scene
          content:
            application/json:
              schema: { $ref: "#/components/schemas/SceneInfo" }
        "404": { $ref: "#/components/responses/Error" }
    delete:
      summary: Close a scene
      responses:
        "200":
          description: Closed
          content:
            application/json:
              schema: { $ref: "#/components/schemas/CloseSceneResponse" }
        "404": { $ref: "#/components/responses/Error" }
  /v1/scenes/{id}/measurements:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string, pattern: "^[A-Za-z0-9._:-]{1,128}$" } }
    post:
      summary: Send a measurement (the scene is created on its first message) and optionally ask for a prediction
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/TrackRequest" }
      responses:
        "200":
          description: Updated estimate (and prediction when asked)
          content:
            application/json:
              schema: { $ref: "#/components/schemas/TrackResponse" }
        "400": { $ref: "#/components/responses/Error" }
        "404": { $ref: "#/components/responses/Error" }
        "412": { $ref: "#/components/responses/Error" }
        "413": { $ref: "#/components/responses/Error" }
        "415": { $ref: "#/components/responses/Error" }
        "429": { $ref: "#/components/responses/Error" }
  /v1/detection-scenes:
    post:
      summary: Open a detection scene (raw detections in; the service builds every agent's layout: a vehicle's six-car neighbourhood on the road, or a person's nearest neighbours in world metres for a pedestrian model)
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/OpenDetectionSceneRequest" }
      responses:
        "201":
          description: The scene
          content:
            application/json:
              schema: { $ref: "#/components/schemas/DetectionSceneInfo" }
        "400": { $ref: "#/components/responses/Error" }
        "404": { $ref: "#/components/responses/Error" }
        "409": { $ref: "#/components/responses/Error" }
        "429": { $ref: "#/components/responses/Error" }
  /v1/detection-scenes/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string, pattern: "^[A-Za-z0-9._:-]{1,128}$" } }
    delete:
      summary: Close a detection scene
      responses:
        "200":
          description: Closed
          content:
            application/json:
              schema: { $ref: "#/components/schemas/CloseDetectionSceneResponse" }
        "404": { $ref: "#/components/responses/Error" }
  /v1/detection-scenes/{id}/detections:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string, pattern: "^[A-Za-z0-9._:-]{1,128}$" } }
    post:
      summary: Send one frame of detections (vehicles, or people for a pedestrian model); answered per tracked agent (estimate, neighbours, optional forecast)
      requestBody:
        required: true
        content:
          application/json:
            schema: { $ref: "#/components/schemas/PushDetectionsRequest" }
      responses:
        "200":
          description: Every tracked agent's answer
          content:
            application/json:
              schema: { $ref: "#/components/schemas/PushDetectionsResponse" }
        "400": { $ref: "#/components/responses/Error" }
        "404": { $ref: "#/components/responses/Error" }
        "413": { $ref: "#/components/responses/Error" }
        "429": { $ref: "#/components/responses/Error" }
  /v1/models:
    get:
      summary: Loaded models and the default
      responses:
        "200":
          description: Models
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ListModelsResponse" }
  /v1/models/{id}:
    parameters:
      - { name: id, in: path, required: true, schema: { type: string } }
    get:
      summary: One model
      responses:
        "200":
          description: The model
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ModelInfo" }
        "404": { $ref: "#/components/responses/Error" }
  /v1/admin/reload:
    post:
      summary: Reload every model directory (validated before the swap; on failure the old models keep serving)
      responses:
        "200":
          description: The new model set
          content:
            application/json:
              schema: { $ref: "#/components/schemas/ReloadModelsResponse" }
        "412": { $ref: "#/components/responses/Error" }
  /healthz:
    get:
      summary: Liveness (the process answers)
      security: [{}]
      responses:
        "200":
          description: Alive
          content:
            application/json:
              schema: { type: object, properties: { status: { type: string, enum: [ok] } } }
  /readyz:
    get:
      summary: Readiness (models loaded and not shutting down)
      security: [{}]
      responses:
        "200":
          description: Ready
          content:
            application/json:
              schema:
                type: object
                properties:
                  status: { type: string, enum: [ready] }
                  models: { type: array, items: { type: string } }
                  default_model: { type: string }
        "503":
          description: Loading models or shutting down
  /metrics:
    get:
      summary: Prometheus metrics (text exposition format 0.0.4)
      security: [{}]
      responses:
        "200":
          description: Metrics
          content:
            text/plain: { schema: { type: string } }
components:
  securitySchemes:
    bearer: { type: http, scheme: bearer }
  responses:
    Error:
      description: An error; `field` names the offending request field (e.g. measurement.agents[1].values[0])
      content:
        application/json:
          schema: { $ref: "#/components/schemas/ErrorBody" }
  schemas:
    ErrorBody:
      type: object
      properties:
        error: { $ref: "#/components/schemas/ErrorDetail" }
    # The schemas below mirror the proto messages field by field (proto names);
    # tests/service_docs.rs checks them against the compiled descriptor set.
    PredictRequest:
      type: object
      properties:
        model: { type: string }
        history: { type: array, items: { $ref: "#/components/schemas/HistoryStep" } }
        timestamp: { type: number, format: double }
        options: { $ref: "#/components/schemas/PredictionOptions" }
    PredictResponse:
      type: object
      properties:
        prediction: { $ref: "#/components/schemas/Prediction" }
    OpenSceneRequest:
      type: object
      properties:
        scene_id: { type: string }
        options: { $ref: "#/components/schemas/SceneOptions" }
    SceneInfo:
      type: object
      properties:
        scene_id: { type: string }
        model: { type: string }
        options: { $ref: "#/components/schemas/SceneOptions" }
        measurements: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        idle_seconds: { type: number, format: double }
        expires_in_seconds: { type: number, format: double }
        estimate: { $ref: "#/components/schemas/SceneEstimate" }
        evictable: { type: boolean }
    TrackRequest:
      type: object
      properties:
        scene_id: { type: string, description: "optional here (the path names the scene); must match if given" }
        options: { $ref: "#/components/schemas/SceneOptions" }
        measurement: { $ref: "#/components/schemas/Measurement" }
        predict: { $ref: "#/components/schemas/PredictionOptions" }
    TrackResponse:
      type: object
      properties:
        scene_id: { type: string }
        sequence: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        created: { type: boolean }
        estimate: { $ref: "#/components/schemas/SceneEstimate" }
        prediction: { $ref: "#/components/schemas/Prediction" }
        error: { $ref: "#/components/schemas/ErrorDetail" }
    OpenDetectionSceneRequest:
      type: object
      properties:
        scene_id: { type: string }
        options: { $ref: "#/components/schemas/DetectionSceneOptions" }
    DetectionSceneOptions:
      type: object
      properties:
        model: { type: string, description: "empty = highway; its system decides the frame: road (highway) or world metres (pedestrian)" }
        lanes: { $ref: "#/components/schemas/LaneGeometry" }
        of_interest: { type: array, items: { type: string }, description: "agents that get a filter and an answer; empty = all" }
        leave_after_s: { type: number, format: double, description: "0 = 1 s" }
        position_std_m: { type: number, format: double, description: "0 = 0.3 m (road) or 0.2 m per axis (world)" }
        speed_std_mps: { type: number, format: double, description: "0 = 0.5 m/s" }
        max_agents: { type: integer, format: uint32, description: "0 = 64, at most 256" }
        num_particles: { type: integer, format: uint32 }
        max_components: { type: integer, format: uint32 }
        seed: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
    LaneGeometry:
      type: object
      properties:
        widths_m: { type: array, items: { type: number, format: double }, description: "lane widths, leftmost first" }
        left_edge_d_m: { type: number, format: double }
    DetectionSceneInfo:
      type: object
      properties:
        scene_id: { type: string }
        model: { type: string }
        frames: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        particles: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
    PushDetectionsRequest:
      type: object
      properties:
        scene_id: { type: string, description: "optional here (the path names the scene); must match if given" }
        timestamp: { type: number, format: double }
        detections: { type: array, items: { $ref: "#/components/schemas/Detection" }, description: "road scenes" }
        forecast: { $ref: "#/components/schemas/DetectionForecastOptions" }
        people: { type: array, items: { $ref: "#/components/schemas/PersonDetection" }, description: "world-frame scenes (pedestrian models)" }
    PersonDetection:
      type: object
      properties:
        id: { type: string }
        x_m: { type: number, format: double }
        y_m: { type: number, format: double }
    Detection:
      type: object
      properties:
        id: { type: string }
        s_m: { type: number, format: double }
        d_m: { type: number, format: double }
        speed_mps: { type: number, format: double, description: "optional" }
    DetectionForecastOptions:
      type: object
      properties:
        horizon: { type: integer, format: uint32, description: "model steps (0.2 s highway, 0.4 s pedestrian); 0 = no forecast" }
        num_samples: { type: integer, format: uint32 }
        include_samples: { type: boolean }
        seed: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
    PushDetectionsResponse:
      type: object
      properties:
        scene_id: { type: string }
        grid_time: { type: number, format: double, description: "absent before the first grid step" }
        steps_processed: { type: integer, format: uint32 }
        vehicles: { type: integer, format: uint32, description: "agents (vehicles or people) in the scene" }
        left: { type: array, items: { type: string } }
        answers: { type: array, items: { $ref: "#/components/schemas/VehicleAnswer" }, description: "road scenes" }
        people: { type: array, items: { $ref: "#/components/schemas/PersonAnswer" }, description: "world-frame scenes" }
    PersonAnswer:
      type: object
      properties:
        id: { type: string }
        tracking: { type: boolean, description: "false while its first window (3.2 s) collects" }
        state: { $ref: "#/components/schemas/WorldState" }
        neighbours: { type: array, items: { $ref: "#/components/schemas/PersonNeighbour" } }
        remaps: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        forecast: { $ref: "#/components/schemas/PersonForecast" }
    WorldState:
      type: object
      properties:
        x_m: { type: number, format: double }
        y_m: { type: number, format: double }
        vx_mps: { type: number, format: double }
        vy_mps: { type: number, format: double }
    PersonNeighbour:
      type: object
      properties:
        slot: { type: integer, format: uint32, description: "1 = nearest" }
        id: { type: string }
        present: { type: boolean }
        state: { $ref: "#/components/schemas/WorldState" }
    PersonForecast:
      type: object
      properties:
        times: { type: array, items: { type: number, format: double } }
        num_samples: { type: integer, format: uint32 }
        people: { type: array, items: { $ref: "#/components/schemas/PathForecast" } }
    PathForecast:
      type: object
      properties:
        id: { type: string }
        mean_x_m: { type: array, items: { type: number, format: double } }
        mean_y_m: { type: array, items: { type: number, format: double } }
        x_p05_m: { type: array, items: { type: number, format: double } }
        x_p95_m: { type: array, items: { type: number, format: double } }
        y_p05_m: { type: array, items: { type: number, format: double } }
        y_p95_m: { type: array, items: { type: number, format: double } }
        samples: { type: array, items: { type: number, format: double }, description: "[num_samples, horizon, 2] (x, y)" }
    VehicleAnswer:
      type: object
      properties:
        id: { type: string }
        lane: { type: integer, format: uint32, description: "0 = off every lane" }
        tracking: { type: boolean }
        state: { $ref: "#/components/schemas/RoadState" }
        neighbours: { type: array, items: { $ref: "#/components/schemas/NeighbourState" } }
        remaps: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        forecast: { $ref: "#/components/schemas/VehicleForecast" }
    RoadState:
      type: object
      properties:
        s_m: { type: number, format: double }
        d_m: { type: number, format: double }
        speed_mps: { type: number, format: double }
    NeighbourState:
      type: object
      properties:
        slot: { type: string }
        id: { type: string }
        present: { type: boolean }
        state: { $ref: "#/components/schemas/RoadState" }
    VehicleForecast:
      type: object
      properties:
        times: { type: array, items: { type: number, format: double } }
        num_samples: { type: integer, format: uint32 }
        cars: { type: array, items: { $ref: "#/components/schemas/CarForecast" } }
    CarForecast:
      type: object
      properties:
        id: { type: string }
        mean_s_m: { type: array, items: { type: number, format: double } }
        mean_d_m: { type: array, items: { type: number, format: double } }
        s_p05_m: { type: array, items: { type: number, format: double } }
        s_p95_m: { type: array, items: { type: number, format: double } }
        d_p05_m: { type: array, items: { type: number, format: double } }
        d_p95_m: { type: array, items: { type: number, format: double } }
        samples: { type: array, items: { type: number, format: double }, description: "[num_samples, horizon, 2] (s, d)" }
    CloseDetectionSceneResponse:
      type: object
      properties:
        closed: { type: boolean }
    ListScenesResponse:
      type: object
      properties:
        scenes: { type: array, items: { $ref: "#/components/schemas/SceneInfo" } }
    CloseSceneResponse:
      type: object
      properties:
        closed: { type: boolean }
    ListModelsResponse:
      type: object
      properties:
        models: { type: array, items: { $ref: "#/components/schemas/ModelInfo" } }
        default_model: { type: string }
    ModelInfo:
      type: object
      properties:
        id: { type: string }
        name: { type: string }
        system: { type: string }
        state_dim: { type: integer, format: uint32, minimum: 0 }
        action_dim: { type: integer, format: uint32, minimum: 0 }
        noise_dim: { type: integer, format: uint32, minimum: 0 }
        history_len: { type: integer, format: uint32, minimum: 0 }
        time_step: { type: number, format: double }
        agents: { type: array, items: { $ref: "#/components/schemas/AgentInfo" } }
        state_components: { type: array, items: { type: string } }
        weights_sha256: { type: string }
        metrics: { type: object, additionalProperties: { type: number, format: double } }
        notes: { type: array, items: { type: string } }
        crate_version: { type: string }
        loaded_at_unix_ms: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        calibration: { $ref: "#/components/schemas/CalibrationInfo" }
    CalibrationInfo:
      type: object
      description: how the predictive bands are calibrated (docs/results/calibration.md)
      properties:
        method: { type: string }
        level: { type: number, format: double }
        horizon: { type: integer, format: uint32, minimum: 0, description: "steps fitted for one-off predictions; later steps use the last step's factors" }
        data: { type: string }
        tracked_horizon: { type: integer, format: uint32, minimum: 0, description: "steps fitted for predictions from a tracked scene (0 = they use the one-off factors)" }
        tracked_data: { type: string }
    ReloadModelsResponse:
      type: object
      properties:
        models: { type: array, items: { $ref: "#/components/schemas/ModelInfo" } }
        default_model: { type: string }
    HistoryStep:
      type: object
      properties:
        agents: { type: array, items: { $ref: "#/components/schemas/AgentObservation" } }
    PredictionOptions:
      type: object
      properties:
        horizon: { type: integer, format: uint32, minimum: 0, description: "steps; 0 = no prediction (scene) or the server default (predict)" }
        num_samples: { type: integer, format: uint32, minimum: 0 }
        num_representatives: { type: integer, format: uint32, minimum: 0 }
        quantiles: { type: array, items: { type: number, format: double } }
        omit_samples: { type: boolean }
        seed: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        uncalibrated: { type: boolean, description: "return the generator's raw samples instead of the calibrated ones (default false)" }
    Prediction:
      type: object
      properties:
        model: { type: string }
        times: { type: array, items: { type: number, format: double } }
        samples: { type: array, items: { $ref: "#/components/schemas/JointTrajectory" } }
        summary: { type: array, items: { $ref: "#/components/schemas/AgentSummary" } }
        representatives: { type: array, items: { $ref: "#/components/schemas/JointTrajectory" } }
        agent_modes: { type: array, items: { $ref: "#/components/schemas/AgentModes" } }
        num_samples: { type: integer, format: uint32, minimum: 0 }
        seed: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        calibrated: { type: boolean, description: "the model card's calibration was applied to samples, summary and representatives" }
    SceneOptions:
      type: object
      properties:
        model: { type: string }
        num_particles: { type: integer, format: uint32, minimum: 0 }
        max_components: { type: integer, format: uint32, minimum: 0 }
        measurement_std: { type: array, items: { type: number, format: double } }
        seed: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        initial_history: { type: array, items: { $ref: "#/components/schemas/HistoryStep" } }
        initial_timestamp: { type: number, format: double }
        initial_spread: { type: array, items: { type: number, format: double } }
        process_noise: { type: array, items: { type: number, format: double }, description: "empty = the model card's fitted default; each component keeps the card's kind (relative, absolute or none)" }
        gate_level: { type: number, format: double, description: "chi-square outlier gate level per agent and jointly; unset = the model's default (0.999999), 0 = no gate" }
        student_t_dof: { type: number, format: double, description: "heavy-tailed Student-t likelihood with this many degrees of freedom; unset = Gaussian" }
        reacquire_after: { type: integer, format: uint32, minimum: 0, description: "consecutive rejected measurements before the filter re-seeds around the next one; unset = 5" }
    SceneEstimate:
      type: object
      properties:
        timestamp: { type: number, format: double }
        step: { type: string, format: uint64, description: "64-bit integer: written as a string, read from a string or a number" }
        tracking: { type: boolean, description: "false while the scene collects its first history window" }
        components: { type: array, items: { $ref: "#/components/schemas/MixtureComponent" } }
        effective_sample_size: { type: number, format: double }
        agents: { type: array, items: { $ref: "#/components/schemas/AgentDistribution" } }
        num_particles: { type: integer, format: uint32, minimum: 0 }
        measurements_needed: { type: integer, format: uint32, minimum: 0 }
        measurement_rejected: { type: boolean }
        log_evidence: { type: number, format: double }
        mean: { type: array, items: { type: number, format: double } }
        covariance: { type: array, items: { type: number, format: double } }
        rejection_reason: { type: string, description: "why the last measurement, or part of it, was rejected, or why it re-acquired; empty when applied whole" }
        rejected_agents: { type: array, items: { type: string }, description: "agents whose part of the last measurement the outlier gate left out" }
        reacquired: { type: boolean, description: "the last measurement re-seeded the filter after a run of rejections" }
        consecutive_rejections: { type: integer, format: uint32, minimum: 0 }
    Measurement:
      type: object
      properties:
        timestamp: { type: number, format: double, description: "required; strictly increasing, on the model's time grid" }
        agents: { type: array, items: { $ref: "#/components/schemas/AgentObservation" } }
        exterior: { type: array, items: { $ref: "#/components/schemas/AgentObservation" } }
    ErrorDetail:
      type: object
      properties:
        code: { type: string }
        message: { type: string }
        field: { type: string }
    AgentInfo:
      type: object
      properties:
        agent_id: { type: string }
        components: { type: array, items: { type: string } }
        state_indices: { type: array, items: { type: integer, format: uint32, minimum: 0 } }
    AgentObservation:
      type: object
      properties:
        agent_id: { type: string }
        values: { type: array, items: { type: number, format: double }, description: "the agent's components in ModelInfo order" }
        covariance: { type: array, items: { type: number, format: double }, description: "empty = scene default; d values = diagonal variances; d*d = full row-major covariance" }
    JointTrajectory:
      type: object
      properties:
        probability: { type: number, format: double }
        agents: { type: array, items: { $ref: "#/components/schemas/AgentTrajectory" } }
    AgentSummary:
      type: object
      properties:
        agent_id: { type: string }
        mean: { type: array, items: { type: number, format: double }, description: "[horizon, d]" }
        covariance: { type: array, items: { type: number, format: double }, description: "[horizon, d, d]" }
        quantiles: { type: array, items: { $ref: "#/components/schemas/QuantileBand" } }
    AgentModes:
      type: object
      properties:
        agent_id: { type: string }
        modes: { type: array, items: { $ref: "#/components/schemas/WeightedTrajectory" } }
    MixtureComponent:
      type: object
      properties:
        weight: { type: number, format: double }
        mean: { type: array, items: { type: number, format: double } }
        covariance: { type: array, items: { type: number, format: double } }
        effective_sample_size: { type: number, format: double }
        num_particles: { type: integer, format: uint32, minimum: 0 }
    AgentDistribution:
      type: object
      properties:
        agent_id: { type: string }
        mean: { type: array, items: { type: number, format: double } }
        covariance: { type: array, items: { type: number, format: double } }
    AgentTrajectory:
      type: object
      properties:
        agent_id: { type: string }
        values: { type: array, items: { type: number, format: float }, description: "row-major [horizon, d]" }
    QuantileBand:
      type: object
      properties:
        level: { type: number, format: double }
        values: { type: array, items: { type: number, format: double } }
    WeightedTrajectory:
      type: object
      properties:
        probability: { type: number, format: double }
        values: { type: array, items: { type: number, format: float } }
