//! The gRPC adapter: `gantrack.v1.PredictionService` and `AdminService` on tonic,
//! plus the standard health service and server reflection (v1 and v1alpha, so
//! grpcurl 1.8, which speaks only v1alpha, works without proto files).
//!
//! Track streams: messages are handled one at a time in order; a bad message is
//! answered in band (`TrackResponse.error`) and the stream stays open. When the
//! server shuts down, a stream finishes the message in hand, then ends with
//! UNAVAILABLE. A client that vanishes ends the stream's task. The stream is
//! bound to its scene while it runs; a scene the stream created becomes
//! evictable when it ends (see [`Engine::bind_stream`]).
//!
//! Status codes of requests refused before a handler runs: authentication
//! UNAUTHENTICATED; a message that does not decode INVALID_ARGUMENT (the codec,
//! [`super::codec`]); a message over `--max-request-bytes` RESOURCE_EXHAUSTED
//! (tonic says OUT_OF_RANGE; [`edge`] rewrites it, and no handler of ours
//! answers OUT_OF_RANGE). [`edge`] also counts these requests in the metrics.

use std::pin::Pin;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Instant;

use axum::http::HeaderValue;

use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::{Instrument, debug, info_span, warn};

use super::auth::BearerAuth;
use super::convert;
use super::engine::{Engine, SceneOrigin};
use super::error::{ErrorKind, ServiceError};
use super::pb;
use super::pb::admin_service_server::{AdminService, AdminServiceServer};
use super::pb::prediction_service_server::{PredictionService, PredictionServiceServer};
use super::request::check_scene_id;
use super::telemetry::record_request;

/// A tonic status for a service error; the field leads the message.
pub fn status(e: &ServiceError) -> Status {
    let code = match e.kind {
        ErrorKind::InvalidArgument => tonic::Code::InvalidArgument,
        ErrorKind::NotFound => tonic::Code::NotFound,
        ErrorKind::AlreadyExists => tonic::Code::AlreadyExists,
        ErrorKind::ResourceExhausted => tonic::Code::ResourceExhausted,
        ErrorKind::FailedPrecondition => tonic::Code::FailedPrecondition,
        ErrorKind::Unauthenticated => tonic::Code::Unauthenticated,
        ErrorKind::Unavailable => tonic::Code::Unavailable,
        ErrorKind::Internal => tonic::Code::Internal,
    };
    Status::new(code, e.to_string())
}

fn code_name(code: tonic::Code) -> &'static str {
    match code {
        tonic::Code::Ok => "OK",
        tonic::Code::Cancelled => "CANCELLED",
        tonic::Code::InvalidArgument => "INVALID_ARGUMENT",
        tonic::Code::NotFound => "NOT_FOUND",
        tonic::Code::AlreadyExists => "ALREADY_EXISTS",
        tonic::Code::ResourceExhausted => "RESOURCE_EXHAUSTED",
        tonic::Code::FailedPrecondition => "FAILED_PRECONDITION",
        tonic::Code::Unauthenticated => "UNAUTHENTICATED",
        tonic::Code::Unavailable => "UNAVAILABLE",
        tonic::Code::OutOfRange => "OUT_OF_RANGE",
        tonic::Code::Unimplemented => "UNIMPLEMENTED",
        tonic::Code::Internal => "INTERNAL",
        tonic::Code::DeadlineExceeded => "DEADLINE_EXCEEDED",
        tonic::Code::DataLoss => "DATA_LOSS",
        tonic::Code::Aborted => "ABORTED",
        tonic::Code::PermissionDenied => "PERMISSION_DENIED",
        _ => "UNKNOWN",
    }
}

/// Set by a handler in the request's extensions: the request reached it, so the
/// handler records its own metrics and [`edge`] must not count it again.
#[derive(Debug, Clone, Default)]
struct HandlerReached(Arc<AtomicBool>);

fn mark_reached(extensions: &tonic::Extensions) {
    if let Some(flag) = extensions.get::<HandlerReached>() {
        flag.0.store(true, Ordering::SeqCst);
    }
}

/// A stream's input error as the status to answer: an oversized message is
/// RESOURCE_EXHAUSTED (tonic says OUT_OF_RANGE), anything else as it came.
fn input_status(status: Status) -> Status {
    if status.code() == tonic::Code::OutOfRange {
        Status::resource_exhausted(status.message().to_string())
    } else {
        status
    }
}

/// Runs a unary handler on the request's message with a span and metrics.
async fn unary<M, T, Fut>(
    method: &'static str,
    request: Request<M>,
    f: impl FnOnce(M) -> Fut,
) -> Result<Response<T>, Status>
where
    Fut: Future<Output = Result<T, ServiceError>>,
{
    mark_reached(request.extensions());
    let started = Instant::now();
    let result = f(request.into_inner()).instrument(info_span!("request", protocol = "grpc", method)).await;
    let outcome = match &result {
        Ok(_) => "OK",
        Err(e) => e.kind.code_name(),
    };
    record_request("grpc", method, outcome, started.elapsed());
    match result {
        Ok(v) => Ok(Response::new(v)),
        Err(e) => {
            debug!(method, error = %e, "request failed");
            Err(status(&e))
        }
    }
}

/// The prediction service implementation.
#[derive(Clone)]
pub struct GrpcService {
    engine: Arc<Engine>,
}

impl GrpcService {
    /// A service over the engine.
    pub fn new(engine: Arc<Engine>) -> Self {
        Self { engine }
    }

    /// Handles one scene message (stream or unary).
    async fn scene_message(
        &self,
        request: pb::TrackRequest,
        bound: &str,
        sequence: u64,
        origin: SceneOrigin,
    ) -> Result<pb::TrackResponse, ServiceError> {
        if !request.scene_id.is_empty() && !bound.is_empty() && request.scene_id != bound {
            return Err(ServiceError::invalid(
                "scene_id",
                format!("this stream is bound to scene '{bound}', not '{}'", request.scene_id),
            ));
        }
        let id = if request.scene_id.is_empty() { bound.to_string() } else { request.scene_id.clone() };
        let (spec, measurement, predict) = convert::track_parts(request);
        let out = self.engine.update_scene(&id, spec.as_ref(), measurement, predict, origin).await?;
        Ok(convert::update(&out, sequence))
    }
}

type TrackStream = Pin<Box<dyn Stream<Item = Result<pb::TrackResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PredictionService for GrpcService {
    type TrackStream = TrackStream;

    async fn track(&self, request: Request<Streaming<pb::TrackRequest>>) -> Result<Response<TrackStream>, Status> {
        mark_reached(request.extensions());
        let peer = request.remote_addr().map(|a| a.to_string()).unwrap_or_default();
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(8);
        let service = self.clone();
        let mut shutdown = self.engine.shutdown_signal();
        let span = info_span!("track_stream", peer = %peer);
        tokio::spawn(
            async move {
                let mut bound = String::new();
                // Held while the stream runs; dropping it releases the scene.
                let mut _binding = None;
                let mut sequence = 0u64;
                loop {
                    if *shutdown.borrow() {
                        let _ = tx.send(Err(Status::unavailable("the server is shutting down"))).await;
                        break;
                    }
                    let next = tokio::select! {
                        _ = shutdown.changed() => continue,
                        next = inbound.message() => next,
                    };
                    let message = match next {
                        Ok(Some(m)) => m,
                        Ok(None) => break,
                        Err(status) => {
                            // A message over the size limit, one that does not decode, or a
                            // broken client: the stream cannot go on.
                            let status = input_status(status);
                            warn!(
                                code = code_name(status.code()),
                                message = status.message(),
                                "track stream input failed"
                            );
                            record_request("grpc", "Track", code_name(status.code()), std::time::Duration::ZERO);
                            let _ = tx.send(Err(status)).await;
                            break;
                        }
                    };
                    let started = Instant::now();
                    let result = service.scene_message(message, &bound, sequence, SceneOrigin::Stream).await;
                    let response = match result {
                        Ok(r) => {
                            // Bind on the first answered message, and again if this message
                            // re-created a scene that was closed under the stream.
                            if bound.is_empty() || r.created {
                                _binding = service.engine.bind_stream(&r.scene_id);
                            }
                            if bound.is_empty() {
                                bound = r.scene_id.clone();
                            }
                            record_request("grpc", "Track", "OK", started.elapsed());
                            r
                        }
                        Err(e) => {
                            record_request("grpc", "Track", e.kind.code_name(), started.elapsed());
                            debug!(sequence, error = %e, "track message rejected");
                            pb::TrackResponse {
                                scene_id: bound.clone(),
                                sequence,
                                error: Some(convert::error_detail(&e)),
                                ..Default::default()
                            }
                        }
                    };
                    sequence += 1;
                    if tx.send(Ok(response)).await.is_err() {
                        debug!("client went away");
                        break;
                    }
                }
            }
            .instrument(span),
        );
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn update_scene(&self, request: Request<pb::TrackRequest>) -> Result<Response<pb::TrackResponse>, Status> {
        unary("UpdateScene", request, |request| async move {
            check_scene_id(&request.scene_id)?;
            self.scene_message(request, "", 0, SceneOrigin::Unary).await
        })
        .await
    }

    async fn predict(&self, request: Request<pb::PredictRequest>) -> Result<Response<pb::PredictResponse>, Status> {
        unary("Predict", request, |request| async move {
            let (model, out) = self.engine.predict(convert::one_off(request)).await?;
            Ok(pb::PredictResponse { prediction: Some(convert::prediction(&out, &model.layout)) })
        })
        .await
    }

    async fn open_scene(&self, request: Request<pb::OpenSceneRequest>) -> Result<Response<pb::SceneInfo>, Status> {
        unary("OpenScene", request, |request| async move {
            let spec = convert::scene_spec(request.options.unwrap_or_default());
            let view = self.engine.open_scene(&request.scene_id, &spec).await?;
            Ok(convert::scene_info(&view, true))
        })
        .await
    }

    async fn get_scene(&self, request: Request<pb::GetSceneRequest>) -> Result<Response<pb::SceneInfo>, Status> {
        unary("GetScene", request, |request| async move {
            let view = self.engine.scene(&request.scene_id)?;
            Ok(convert::scene_info(&view, true))
        })
        .await
    }

    async fn list_scenes(
        &self,
        request: Request<pb::ListScenesRequest>,
    ) -> Result<Response<pb::ListScenesResponse>, Status> {
        unary("ListScenes", request, |_| async move {
            let scenes = self.engine.scenes().iter().map(|v| convert::scene_info(v, false)).collect();
            Ok(pb::ListScenesResponse { scenes })
        })
        .await
    }

    async fn close_scene(
        &self,
        request: Request<pb::CloseSceneRequest>,
    ) -> Result<Response<pb::CloseSceneResponse>, Status> {
        unary("CloseScene", request, |request| async move {
            self.engine.close_scene(&request.scene_id)?;
            Ok(pb::CloseSceneResponse { closed: true })
        })
        .await
    }

    async fn list_models(
        &self,
        request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        unary("ListModels", request, |_| async move {
            let set = self.engine.models()?;
            Ok(convert::model_list(&set))
        })
        .await
    }

    async fn get_model(&self, request: Request<pb::GetModelRequest>) -> Result<Response<pb::ModelInfo>, Status> {
        unary("GetModel", request, |request| async move {
            let model = self.engine.models()?.get(&request.model)?;
            Ok(convert::model_info(&model))
        })
        .await
    }
}

/// The admin service implementation.
#[derive(Clone)]
pub struct GrpcAdmin {
    engine: Arc<Engine>,
}

#[tonic::async_trait]
impl AdminService for GrpcAdmin {
    async fn reload_models(
        &self,
        request: Request<pb::ReloadModelsRequest>,
    ) -> Result<Response<pb::ReloadModelsResponse>, Status> {
        unary("ReloadModels", request, |_| async move {
            let set = self.engine.load_models().await?;
            let list = convert::model_list(&set);
            Ok(pb::ReloadModelsResponse { models: list.models, default_model: list.default_model })
        })
        .await
    }
}

/// The tonic interceptor that checks the bearer token.
#[derive(Clone)]
pub struct AuthInterceptor(pub BearerAuth);

impl tonic::service::Interceptor for AuthInterceptor {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let header = request.metadata().get("authorization").map(|v| v.as_bytes());
        match self.0.check(header) {
            Ok(()) => Ok(request),
            // Counted by `edge` (the request never reaches a handler).
            Err(e) => Err(status(&e)),
        }
    }
}

/// Every gRPC service of the server (prediction, admin, health, reflection v1
/// and v1alpha), with message size limits and authentication applied.
pub fn routes<H>(engine: Arc<Engine>, auth: BearerAuth, health: H) -> Result<tonic::service::Routes, String>
where
    H: tonic::codegen::Service<
            tonic::codegen::http::Request<tonic::body::Body>,
            Response = tonic::codegen::http::Response<tonic::body::Body>,
            Error = std::convert::Infallible,
        > + tonic::server::NamedService
        + Clone
        + Send
        + Sync
        + 'static,
    H::Future: Send + 'static,
{
    use tonic::service::interceptor::InterceptedService;
    let limits = engine.limits().clone();
    let prediction = PredictionServiceServer::new(GrpcService::new(engine.clone()))
        .max_decoding_message_size(limits.max_request_bytes)
        .max_encoding_message_size(limits.max_response_bytes);
    let admin = AdminServiceServer::new(GrpcAdmin { engine })
        .max_decoding_message_size(limits.max_request_bytes)
        .max_encoding_message_size(limits.max_response_bytes);
    let reflection = || {
        tonic_reflection::server::Builder::configure()
            .register_encoded_file_descriptor_set(pb::FILE_DESCRIPTOR_SET)
            .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
    };
    let reflection_v1 = reflection().build_v1().map_err(|e| format!("reflection: {e}"))?;
    let reflection_v1alpha = reflection().build_v1alpha().map_err(|e| format!("reflection: {e}"))?;
    let routes = tonic::service::Routes::new(InterceptedService::new(prediction, AuthInterceptor(auth.clone())))
        .add_service(InterceptedService::new(admin, AuthInterceptor(auth)))
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha);
    Ok(routes.into_axum_router().layer(axum::middleware::from_fn(edge)).into())
}

/// The methods of `gantrack.v1`, for the metrics' `method` label (a fixed set,
/// whatever paths clients send).
const METHODS: [&str; 10] = [
    "Track",
    "UpdateScene",
    "Predict",
    "OpenScene",
    "GetScene",
    "ListScenes",
    "CloseScene",
    "ListModels",
    "GetModel",
    "ReloadModels",
];

/// The gRPC status code of a `grpc-status` header value.
fn header_code(value: &HeaderValue) -> Option<tonic::Code> {
    value.to_str().ok()?.parse::<i32>().ok().map(tonic::Code::from_i32)
}

/// Around every gRPC call: an error answered before any handler ran (a
/// trailers-only response, its status in the headers) gets the documented code
/// (OUT_OF_RANGE for an oversized message becomes RESOURCE_EXHAUSTED) and is
/// counted in the metrics, which the handlers do for everything else.
pub async fn edge(mut request: axum::extract::Request, next: axum::middleware::Next) -> axum::response::Response {
    let started = Instant::now();
    let path = request.uri().path().to_string();
    let reached = HandlerReached::default();
    request.extensions_mut().insert(reached.clone());
    let mut response = next.run(request).await;
    let Some(mut code) = response.headers().get("grpc-status").and_then(header_code) else {
        return response;
    };
    if code == tonic::Code::OutOfRange {
        code = tonic::Code::ResourceExhausted;
        response.headers_mut().insert("grpc-status", HeaderValue::from(code as i32));
    }
    if code != tonic::Code::Ok
        && !reached.0.load(Ordering::SeqCst)
        && let Some(service_method) = path.strip_prefix("/gantrack.v1.")
    {
        let name = service_method.rsplit('/').next().unwrap_or("");
        let method = METHODS.iter().find(|m| **m == name).copied().unwrap_or("unknown");
        record_request("grpc", method, code_name(code), started.elapsed());
    }
    response
}
