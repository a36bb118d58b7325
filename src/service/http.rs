//! The HTTP/JSON adapter on axum. Bodies are the protobuf messages of
//! `gantrack.v1` as JSON (snake_case field names; absent fields take their
//! defaults). Errors are `{"error": {"code", "message", "field"}}` with the HTTP
//! status of the error kind (400, 401, 404, 409, 412, 413, 429, 500, 503).
//!
//! Routes (see `deploy/openapi.yaml`):
//! `POST /v1/predict`, `POST /v1/scenes`, `GET /v1/scenes`, `GET /v1/scenes/{id}`,
//! `DELETE /v1/scenes/{id}`, `POST /v1/scenes/{id}/measurements`, `GET /v1/models`,
//! `GET /v1/models/{id}`, `POST /v1/admin/reload`, and the open `GET /healthz`,
//! `GET /readyz`, `GET /metrics`.

use std::sync::Arc;
use std::time::Instant;

use axum::extract::rejection::JsonRejection;
use axum::extract::{DefaultBodyLimit, MatchedPath, Path, Request, State};
use axum::http::{HeaderValue, StatusCode, header};
use axum::middleware::{self, Next};
use axum::response::{IntoResponse, Response};
use axum::routing::{get, post};
use axum::{Json, Router};
use metrics_exporter_prometheus::PrometheusHandle;
use serde::Serialize;
use tracing::info_span;

use super::auth::BearerAuth;
use super::convert;
use super::engine::Engine;
use super::error::{ErrorKind, ServiceError};
use super::pb;

/// Shared state of the HTTP handlers.
#[derive(Clone)]
pub struct HttpState {
    engine: Arc<Engine>,
    metrics: Option<PrometheusHandle>,
    auth: BearerAuth,
}

/// An error as an HTTP response.
pub struct HttpError(pub ServiceError);

impl From<ServiceError> for HttpError {
    fn from(e: ServiceError) -> Self {
        Self(e)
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

impl IntoResponse for HttpError {
    fn into_response(self) -> Response {
        let e = &self.0;
        let status = StatusCode::from_u16(e.kind.http_status()).unwrap_or(StatusCode::INTERNAL_SERVER_ERROR);
        let body = ErrorBody { error: ErrorFields { code: e.kind.code_name(), message: &e.message, field: &e.field } };
        (status, Json(body)).into_response()
    }
}

/// A body that failed to parse, as a 400 (or 413 for an oversized body, 415 for a wrong content type).
fn rejection(r: JsonRejection) -> Response {
    let status = r.status();
    let kind =
        if status == StatusCode::PAYLOAD_TOO_LARGE { ErrorKind::ResourceExhausted } else { ErrorKind::InvalidArgument };
    let message = r.body_text();
    let body = ErrorBody { error: ErrorFields { code: kind.code_name(), message: &message, field: "body" } };
    (status, Json(body)).into_response()
}

type Body<T> = Result<Json<T>, JsonRejection>;

fn json<T: Serialize>(v: T) -> Response {
    Json(v).into_response()
}

async fn predict(State(s): State<HttpState>, body: Body<pb::PredictRequest>) -> Response {
    let Json(request) = match body {
        Ok(b) => b,
        Err(r) => return rejection(r),
    };
    match s.engine.predict(convert::one_off(request)).await {
        Ok((model, out)) => json(pb::PredictResponse { prediction: Some(convert::prediction(&out, &model.layout)) }),
        Err(e) => HttpError(e).into_response(),
    }
}

async fn open_scene(State(s): State<HttpState>, body: Body<pb::OpenSceneRequest>) -> Response {
    let Json(request) = match body {
        Ok(b) => b,
        Err(r) => return rejection(r),
    };
    let spec = convert::scene_spec(request.options.unwrap_or_default());
    match s.engine.open_scene(&request.scene_id, &spec).await {
        Ok(view) => (StatusCode::CREATED, Json(convert::scene_info(&view, true))).into_response(),
        Err(e) => HttpError(e).into_response(),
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

async fn measurement(State(s): State<HttpState>, Path(id): Path<String>, body: Body<pb::TrackRequest>) -> Response {
    let Json(request) = match body {
        Ok(b) => b,
        Err(r) => return rejection(r),
    };
    if !request.scene_id.is_empty() && request.scene_id != id {
        let e = ServiceError::invalid(
            "scene_id",
            format!("'{}' differs from the scene '{id}' in the path", request.scene_id),
        );
        return HttpError(e).into_response();
    }
    let (spec, measurement, predict) = convert::track_parts(request);
    match s.engine.update_scene(&id, spec.as_ref(), measurement, predict).await {
        Ok(out) => json(convert::update(&out, 0)),
        Err(e) => HttpError(e).into_response(),
    }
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
        None => HttpError(ServiceError::internal("no metrics recorder is installed")).into_response(),
    }
}

async fn not_found(request: Request) -> Response {
    let e = ServiceError::not_found("", format!("no route {} {}", request.method(), request.uri().path()));
    HttpError(e).into_response()
}

/// Checks the bearer token on the API routes.
async fn authenticate(State(s): State<HttpState>, request: Request, next: Next) -> Response {
    let header = request.headers().get(header::AUTHORIZATION).map(|v| v.as_bytes());
    match s.auth.check(header) {
        Ok(()) => next.run(request).await,
        Err(e) => HttpError(e).into_response(),
    }
}

fn outcome(status: StatusCode) -> &'static str {
    match status.as_u16() {
        200..=299 => "OK",
        400 | 415 | 422 => "INVALID_ARGUMENT",
        401 => "UNAUTHENTICATED",
        404 => "NOT_FOUND",
        409 => "ALREADY_EXISTS",
        412 => "FAILED_PRECONDITION",
        413 | 429 => "RESOURCE_EXHAUSTED",
        503 => "UNAVAILABLE",
        _ => "INTERNAL",
    }
}

/// Counts and times every request by route and outcome, inside a span.
async fn observe(request: Request, next: Next) -> Response {
    let route =
        request.extensions().get::<MatchedPath>().map(|p| p.as_str().to_string()).unwrap_or_else(|| "unmatched".into());
    let method = format!("{} {route}", request.method());
    let started = Instant::now();
    let span = info_span!("request", protocol = "http", method = %method);
    let response = tracing::Instrument::instrument(next.run(request), span).await;
    let status = response.status();
    let labels = [("protocol", "http".to_string()), ("method", method), ("outcome", outcome(status).to_string())];
    metrics::counter!("gantrack_requests_total", &labels).increment(1);
    metrics::histogram!("gantrack_request_duration_seconds", &labels).record(started.elapsed().as_secs_f64());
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
        .route("/v1/models", get(list_models))
        .route("/v1/models/{id}", get(get_model))
        .route("/v1/admin/reload", post(reload))
        .route_layer(middleware::from_fn_with_state(state.clone(), authenticate));
    let open = Router::new()
        .route("/healthz", get(healthz))
        .route("/readyz", get(readyz))
        .route("/metrics", get(metrics_text));
    // route_layer: the request's matched route is known inside it (a router-wide
    // layer would run before routing); unmatched paths go to the fallback uncounted.
    api.merge(open)
        .route_layer(middleware::from_fn(observe))
        .fallback(not_found)
        .layer(DefaultBodyLimit::max(limit))
        .with_state(state)
}
