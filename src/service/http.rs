//! The HTTP/JSON adapter on axum. Bodies are the protobuf messages of
//! `gantrack.v1` in the canonical protobuf JSON mapping (pbjson, see `build.rs`):
//! requests take lowerCamelCase or proto (snake_case) field names and 64-bit
//! integers as strings or numbers, and a field the message does not have is a
//! 400 naming it; responses use the proto field names, write every field
//! (defaults included) and 64-bit integers as strings.
//!
//! Every error, including those of the HTTP layer itself (unknown route, wrong
//! method, wrong content type, oversized body or URI, a body that does not
//! parse), is `{"error": {"code", "message", "field"}}` with the HTTP status of
//! the table in [`super::error`].
//!
//! Routes (see `deploy/openapi.yaml`):
//! `POST /v1/predict`, `POST /v1/scenes`, `GET /v1/scenes`, `GET /v1/scenes/{id}`,
//! `DELETE /v1/scenes/{id}`, `POST /v1/scenes/{id}/measurements`, `GET /v1/models`,
//! `GET /v1/models/{id}`, `POST /v1/admin/reload`, `POST /v1/detection-scenes`,
//! `DELETE /v1/detection-scenes/{id}`, `POST /v1/detection-scenes/{id}/detections`,
//! and the open `GET /healthz`,
//! `GET /readyz`, `GET /metrics`.

use std::sync::Arc;
use std::time::Instant;

use axum::body::Bytes;
use axum::extract::{DefaultBodyLimit, FromRequest, MatchedPath, Path, Request, State};
use axum::http::{HeaderMap, HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use metrics_exporter_prometheus::PrometheusHandle;
use serde::Serialize;
use serde::de::DeserializeOwned;
use tracing::info_span;

use super::auth::BearerAuth;
use super::convert;
use super::detections::convert as detection_convert;
use super::engine::{Engine, SceneOrigin};
use super::error::{ErrorKind, ServiceError};
use super::pb;
use super::telemetry::record_request;

/// Longest request target (path and query) the API reads, bytes; longer ones get 414.
/// (Targets over 64 KiB never reach the server: the HTTP parser refuses them itself.)
pub const MAX_URI_BYTES: usize = 8192;

/// Shared state of the HTTP handlers.
#[derive(Clone)]
pub struct HttpState {
    engine: Arc<Engine>,
    metrics: Option<PrometheusHandle>,
    auth: BearerAuth,
}

/// An error as an HTTP response: the status and the `{"error": ...}` body.
#[derive(Debug)]
pub struct HttpError {
    status: StatusCode,
    code: &'static str,
    message: String,
    field: String,
}

impl From<ServiceError> for HttpError {
    fn from(e: ServiceError) -> Self {
        let status = StatusCode::from_u16(e.kind.http_status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        Self { status, code: e.kind.code_name(), message: e.message, field: e.field }
    }
}

impl HttpError {
    /// An error of the HTTP layer (no engine error kind has this status).
    fn transport(status: StatusCode, code: &'static str, message: impl Into<String>, field: &str) -> Self {
        Self { status, code, message: message.into(), field: field.into() }
    }
}

#[derive(Serialize)]
struct ErrorBody<'a> {
    error: ErrorFields<'a>,
}

#[derive(Serialize)]
struct ErrorFields<'a> {
    code: &'a str,
    message: &'a str,
    field: &'a str,
}

/// The status code name a response stands for, for the metrics' `outcome` label
/// (set on every error response; a response without it is `OK` if 2xx).
#[derive(Debug, Clone, Copy)]
struct Outcome(&'static str);

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        let body = ErrorBody { error: ErrorFields { code: self.code, message: &self.message, field: &self.field } };
        let mut response = (self.status, Json(body)).into_response();
        response.extensions_mut().insert(Outcome(self.code));
        response
    }
}

/// Whether a content type is JSON (`application/json` or `application/*+json`, any parameters).
fn is_json(content_type: &str) -> bool {
    let essence = content_type.split(';').next().unwrap_or("").trim().to_ascii_lowercase();
    essence == "application/json" || (essence.starts_with("application/") && essence.ends_with("+json"))
}

fn check_content_type(headers: &HeaderMap) -> Result<(), HttpError> {
    let given = headers.get(header::CONTENT_TYPE).map(|v| String::from_utf8_lossy(v.as_bytes()).into_owned());
    match given {
        Some(t) if is_json(&t) => Ok(()),
        other => Err(HttpError::transport(
            StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ErrorKind::InvalidArgument.code_name(),
            format!(
                "the body must be JSON: send 'Content-Type: application/json' (got {})",
                other.map_or("no content type".to_string(), |t| format!("'{t}'"))
            ),
            "body",
        )),
    }
}

/// Parses a protobuf-JSON body into `T`; the error names the offending field by
/// its path (`options.numSamples`, `history[3].agents[0].values[0]`), spelled as
/// the client spelled it, or `body` for a body that is not JSON at all.
pub fn decode_json<T: DeserializeOwned>(body: &[u8]) -> Result<T, HttpError> {
    let invalid = |message: String, field: &str| {
        HttpError::transport(StatusCode::BAD_REQUEST, ErrorKind::InvalidArgument.code_name(), message, field)
    };
    if body.iter().all(u8::is_ascii_whitespace) {
        return Err(invalid("the body is empty; send a JSON object ({} takes every default)".into(), "body"));
    }
    let mut de = serde_json::Deserializer::from_slice(body);
    let value: T = serde_path_to_error::deserialize(&mut de).map_err(|e| {
        let path = e.path().to_string();
        let inner = e.into_inner();
        let field = if path == "." || inner.is_syntax() || inner.is_eof() { "body".to_string() } else { path };
        // pbjson reads numbers through an untagged enum whose own message says nothing useful.
        let message = inner.to_string().replace(
            "data did not match any variant of untagged enum Content",
            "expected a number, or a string holding one",
        );
        invalid(message, &field)
    })?;
    de.end().map_err(|e| invalid(format!("trailing characters after the JSON object: {e}"), "body"))?;
    Ok(value)
}

/// A protobuf message in a JSON body (content type, size limit and parse errors
/// answered as [`HttpError`]s).
pub struct PbJson<T>(pub T);

impl<T: DeserializeOwned> FromRequest<HttpState> for PbJson<T> {
    type Rejection = HttpError;

    async fn from_request(request: Request, state: &HttpState) -> Result<Self, HttpError> {
        check_content_type(request.headers())?;
        let bytes = Bytes::from_request(request, state).await.map_err(|r| {
            if r.status() == StatusCode::PAYLOAD_TOO_LARGE {
                HttpError::transport(
                    StatusCode::PAYLOAD_TOO_LARGE,
                    ErrorKind::ResourceExhausted.code_name(),
                    format!(
                        "the body exceeds the limit of {} bytes (--max-request-bytes)",
                        state.engine.limits().max_request_bytes
                    ),
                    "body",
                )
            } else {
                HttpError::transport(
                    r.status(),
                    ErrorKind::InvalidArgument.code_name(),
                    format!("cannot read the body: {}", r.body_text()),
                    "body",
                )
            }
        })?;
        decode_json(&bytes).map(PbJson)
    }
}

fn json<T: Serialize>(v: T) -> Response {
    Json(v).into_response()
}

async fn predict(State(s): State<HttpState>, PbJson(request): PbJson<pb::PredictRequest>) -> Response {
    match s.engine.predict(convert::one_off(request)).await {
        Ok((model, out)) => json(pb::PredictResponse { prediction: Some(convert::prediction(&out, &model.layout)) }),
        Err(e) => HttpError::from(e).into_response(),
    }
}

async fn open_scene(State(s): State<HttpState>, PbJson(request): PbJson<pb::OpenSceneRequest>) -> Response {
    let spec = convert::scene_spec(request.options.unwrap_or_default());
    match s.engine.open_scene(&request.scene_id, &spec).await {
        Ok(view) => (StatusCode::CREATED, Json(convert::scene_info(&view, true))).into_response(),
        Err(e) => HttpError::from(e).into_response(),
    }
}

async fn list_scenes(State(s): State<HttpState>) -> Response {
    let scenes = s.engine.scenes().iter().map(|v| convert::scene_info(v, false)).collect();
    json(pb::ListScenesResponse { scenes })
}

async fn get_scene(State(s): State<HttpState>, Path(id): Path<String>) -> Result<Response, HttpError> {
    Ok(json(convert::scene_info(&s.engine.scene(&id)?, true)))
}

async fn close_scene(State(s): State<HttpState>, Path(id): Path<String>) -> Result<Response, HttpError> {
    s.engine.close_scene(&id)?;
    Ok(json(pb::CloseSceneResponse { closed: true }))
}

/// A body may repeat the scene id of its path, but not name another scene.
fn same_scene(in_body: &str, in_path: &str) -> Result<(), HttpError> {
    if in_body.is_empty() || in_body == in_path {
        return Ok(());
    }
    let e = ServiceError::invalid("scene_id", format!("'{in_body}' differs from the scene '{in_path}' in the path"));
    Err(HttpError::from(e))
}

async fn measurement(
    State(s): State<HttpState>,
    Path(id): Path<String>,
    PbJson(request): PbJson<pb::TrackRequest>,
) -> Response {
    if let Err(e) = same_scene(&request.scene_id, &id) {
        return e.into_response();
    }
    let (spec, measurement, predict) = convert::track_parts(request);
    match s.engine.update_scene(&id, spec.as_ref(), measurement, predict, SceneOrigin::Unary).await {
        Ok(out) => json(convert::update(&out, 0)),
        Err(e) => HttpError::from(e).into_response(),
    }
}

async fn open_detection_scene(
    State(s): State<HttpState>,
    PbJson(request): PbJson<pb::OpenDetectionSceneRequest>,
) -> Response {
    let spec = detection_convert::spec(request.options.unwrap_or_default());
    match s.engine.detections().open(&s.engine, &request.scene_id, &spec).await {
        Ok(view) => (StatusCode::CREATED, Json(detection_convert::info(view))).into_response(),
        Err(e) => HttpError::from(e).into_response(),
    }
}

async fn push_detections(
    State(s): State<HttpState>,
    Path(id): Path<String>,
    PbJson(request): PbJson<pb::PushDetectionsRequest>,
) -> Response {
    if let Err(e) = same_scene(&request.scene_id, &id) {
        return e.into_response();
    }
    let (_, frame, predict) = detection_convert::frame(request);
    match s.engine.detections().push(&s.engine, &id, frame, predict).await {
        Ok(answer) => json(detection_convert::answer(id, answer)),
        Err(e) => HttpError::from(e).into_response(),
    }
}

async fn close_detection_scene(State(s): State<HttpState>, Path(id): Path<String>) -> Result<Response, HttpError> {
    s.engine.detections().close(&s.engine, &id)?;
    Ok(json(pb::CloseDetectionSceneResponse { closed: true }))
}

async fn list_models(State(s): State<HttpState>) -> Result<Response, HttpError> {
    let set = s.engine.models()?;
    Ok(json(convert::model_list(&set)))
}

async fn get_model(State(s): State<HttpState>, Path(id): Path<String>) -> Result<Response, HttpError> {
    let model = s.engine.models()?.get(&id)?;
    Ok(json(convert::model_info(&model)))
}

async fn reload(State(s): State<HttpState>) -> Result<Response, HttpError> {
    let set = s.engine.load_models().await?;
    let list = convert::model_list(&set);
    Ok(json(pb::ReloadModelsResponse { models: list.models, default_model: list.default_model }))
}

async fn healthz() -> Response {
    json(serde_json::json!({"status": "ok"}))
}

async fn readyz(State(s): State<HttpState>) -> Response {
    if s.engine.is_shutting_down() {
        return (StatusCode::SERVICE_UNAVAILABLE, Json(serde_json::json!({"status": "shutting down"}))).into_response();
    }
    match s.engine.models() {
        Ok(set) => {
            let ids: Vec<&str> = set.models.iter().map(|m| m.id.as_str()).collect();
            json(serde_json::json!({"status": "ready", "models": ids, "default_model": set.default_id}))
        }
        Err(_) => {
            (StatusCode::SERVICE_UNAVAILABLE, Json(serde_json::json!({"status": "loading models"}))).into_response()
        }
    }
}

async fn metrics_text(State(s): State<HttpState>) -> Response {
    metrics::gauge!("gantrack_worker_queue_depth").set(s.engine.pool().queued() as f64);
    match &s.metrics {
        Some(handle) => {
            handle.run_upkeep();
            let mut response = handle.render().into_response();
            response
                .headers_mut()
                .insert(header::CONTENT_TYPE, HeaderValue::from_static("text/plain; version=0.0.4; charset=utf-8"));
            response
        }
        None => HttpError::from(ServiceError::internal("no metrics recorder is installed")).into_response(),
    }
}

/// Unknown routes: a JSON 404 (counted under the method label `{METHOD} unmatched`).
async fn not_found(request: Request) -> Response {
    let started = Instant::now();
    let method = format!("{} unmatched", request.method());
    let e = ServiceError::not_found("", format!("no route {} {}", request.method(), request.uri().path()));
    let response = HttpError::from(e).into_response();
    record(&method, &response, started);
    response
}

/// A known route with a method it does not have: a JSON 405 with the `Allow`
/// header axum sets.
async fn method_not_allowed(request: Request) -> Response {
    HttpError::transport(
        StatusCode::METHOD_NOT_ALLOWED,
        "UNIMPLEMENTED",
        format!("{} is not allowed on {}", request.method(), request.uri().path()),
        "",
    )
    .into_response()
}

/// Refuses request targets over [`MAX_URI_BYTES`] with a JSON 414 (before routing).
async fn limit_uri(request: Request, next: Next) -> Response {
    let length = request.uri().path_and_query().map_or(0, |p| p.as_str().len());
    if length > MAX_URI_BYTES {
        let started = Instant::now();
        let method = format!("{} unmatched", request.method());
        let response = HttpError::transport(
            StatusCode::URI_TOO_LONG,
            ErrorKind::InvalidArgument.code_name(),
            format!("the request target has {length} bytes (at most {MAX_URI_BYTES})"),
            "",
        )
        .into_response();
        record(&method, &response, started);
        return response;
    }
    next.run(request).await
}

/// Checks the bearer token on the API routes.
async fn authenticate(State(s): State<HttpState>, request: Request, next: Next) -> Response {
    let header = request.headers().get(header::AUTHORIZATION).map(|v| v.as_bytes());
    match s.auth.check(header) {
        Ok(()) => next.run(request).await,
        Err(e) => HttpError::from(e).into_response(),
    }
}

/// The outcome of a response: the code its error body carries, `OK` for a 2xx
/// answer, else the code of its status (responses axum builds itself).
fn outcome(response: &Response) -> &'static str {
    if let Some(Outcome(code)) = response.extensions().get::<Outcome>() {
        return code;
    }
    match response.status().as_u16() {
        200..=299 => "OK",
        400 | 414 | 415 | 422 => "INVALID_ARGUMENT",
        401 => "UNAUTHENTICATED",
        404 => "NOT_FOUND",
        405 => "UNIMPLEMENTED",
        409 => "ALREADY_EXISTS",
        412 => "FAILED_PRECONDITION",
        413 | 429 => "RESOURCE_EXHAUSTED",
        503 => "UNAVAILABLE",
        _ => "INTERNAL",
    }
}

fn record(method: &str, response: &Response, started: Instant) {
    record_request("http", method, outcome(response), started.elapsed());
}

/// Counts and times every request by route and outcome, inside a span.
async fn observe(request: Request, next: Next) -> Response {
    let route =
        request.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string()).unwrap_or_else(|| "unmatched".into());
    let method = format!("{} {route}", request.method());
    let started = Instant::now();
    let span = info_span!("request", protocol = "http", method = %method);
    let response = tracing::Instrument::instrument(next.run(request), span).await;
    record(&method, &response, started);
    response
}

/// The HTTP router.
pub fn router(engine: Arc<Engine>, metrics: Option<PrometheusHandle>, auth: BearerAuth) -> Router {
    let limit = engine.limits().max_request_bytes;
    let state = HttpState { engine, metrics, auth };
    let api = Router::new()
        .route("/v1/predict", post(predict))
        .route("/v1/scenes", post(open_scene).get(list_scenes))
        .route("/v1/scenes/{id}", get(get_scene).delete(close_scene))
        .route("/v1/scenes/{id}/measurements", post(measurement))
        .route("/v1/detection-scenes", post(open_detection_scene))
        .route("/v1/detection-scenes/{id}", axum::routing::delete(close_detection_scene))
        .route("/v1/detection-scenes/{id}/detections", post(push_detections))
        .route("/v1/models", get(list_models))
        .route("/v1/models/{id}", get(get_model))
        .route("/v1/admin/reload", post(reload))
        .route_layer(middleware::from_fn_with_state(state.clone(), authenticate));
    let open = Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics_text));
    // route_layer: the request's matched route is known inside it (a router-wide
    // layer would run before routing); the fallbacks count their own requests.
    api.merge(open)
        .method_not_allowed_fallback(method_not_allowed)
        .route_layer(middleware::from_fn(observe))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(limit))
        .layer(middleware::from_fn(limit_uri))
        .with_state(state)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn decode_err<T: DeserializeOwned + std::fmt::Debug>(body: &str) -> HttpError {
        decode_json::<T>(body.as_bytes()).unwrap_err()
    }

    #[test]
    fn a_body_naming_another_scene_than_its_path_is_refused() {
        assert!(same_scene("", "a").is_ok());
        assert!(same_scene("a", "a").is_ok());
        let e = same_scene("b", "a").unwrap_err();
        assert_eq!((e.status, e.field.as_str()), (StatusCode::BAD_REQUEST, "scene_id"));
        assert!(e.message.contains("'b' differs from the scene 'a'"), "{}", e.message);
    }

    #[test]
    fn bodies_follow_the_protobuf_json_mapping() {
        // lowerCamelCase and proto names, 64-bit integers as strings or numbers.
        let camel: pb::PredictRequest =
            decode_json(br#"{"options": {"numSamples": 7, "omitSamples": true, "seed": "18446744073709551615"}}"#)
                .unwrap();
        let options = camel.options.unwrap();
        assert_eq!((options.num_samples, options.omit_samples, options.seed), (7, true, Some(u64::MAX)));
        let snake: pb::PredictRequest = decode_json(br#"{"options": {"num_samples": 7, "seed": 1}}"#).unwrap();
        assert_eq!(snake.options.unwrap().seed, Some(1));
        // Unknown fields are refused, with the path of the field as the client spelled it.
        let e = decode_err::<pb::PredictRequest>(r#"{"options": {"numSample": 7}}"#);
        assert_eq!((e.status, e.field.as_str()), (StatusCode::BAD_REQUEST, "options.numSample"));
        assert!(e.message.contains("unknown field"), "{}", e.message);
        // Type errors are 400 (not 422) and name the field.
        let e = decode_err::<pb::PredictRequest>(r#"{"history": [{"agents": [{"values": ["x"]}]}]}"#);
        assert_eq!((e.status, e.field.as_str()), (StatusCode::BAD_REQUEST, "history[0].agents[0].values[0]"));
        let e = decode_err::<pb::PredictRequest>(r#"{"options": {"seed": true}}"#);
        assert_eq!(e.field, "options.seed");
        assert!(e.message.contains("expected a number"), "{}", e.message);
        // Not JSON at all, empty, or trailing garbage: the body.
        for bad in ["{not json", "", "  ", "{} x"] {
            assert_eq!(decode_err::<pb::PredictRequest>(bad).field, "body", "{bad:?}");
        }
    }

    #[test]
    fn responses_write_every_field_with_proto_names_and_64_bit_strings() {
        let response = pb::TrackResponse {
            scene_id: "s".into(),
            estimate: Some(pb::SceneEstimate { step: 3, ..Default::default() }),
            ..Default::default()
        };
        let v = serde_json::to_value(&response).unwrap();
        assert_eq!(v["sequence"], "0");
        assert_eq!(v["created"], false);
        assert_eq!(v["estimate"]["step"], "3");
        assert_eq!(v["estimate"]["tracking"], false);
        assert_eq!(v["estimate"]["measurement_rejected"], false);
        assert_eq!(v["estimate"]["components"], serde_json::json!([]));
        let p = pb::Prediction { seed: (1u64 << 53) + 1, times: vec![0.6], ..Default::default() };
        let text = serde_json::to_string(&p).unwrap();
        assert!(text.contains(r#""seed":"9007199254740993""#) && text.contains(r#""num_samples":0"#), "{text}");
    }

    #[test]
    fn json_content_types() {
        for ok in ["application/json", "application/json; charset=utf-8", "Application/JSON", "application/merge+json"]
        {
            assert!(is_json(ok), "{ok}");
        }
        for bad in ["text/plain", "application/x-www-form-urlencoded", "", "json"] {
            assert!(!is_json(bad), "{bad}");
        }
    }
}
