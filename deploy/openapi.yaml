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
        process_noise: { type: array, items: { type: number, format: double } }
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
