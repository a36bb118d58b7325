//! The gRPC adapter: `gantrack.v1.PredictionService` and `AdminService` on tonic,
//! plus the standard health service and server reflection (v1 and v1alpha, so
//! grpcurl 1.8, which speaks only v1alpha, works without proto files).
//!
//! Track streams: messages are handled one at a time in order; a bad message is
//! answered in band (`TrackResponse.error`) and the stream stays open. When the
//! server shuts down, a stream finishes the message in hand, then ends with
//! UNAVAILABLE. A client that vanishes ends the stream's task; its scene stays
//! until closed or expired.

use std::pin::Pin;
use std::sync::Arc;
use std::time::Instant;

use tokio::sync::mpsc;
use tokio_stream::Stream;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};
use tracing::{Instrument, debug, info_span, warn};

use super::auth::BearerAuth;
use super::convert;
use super::engine::Engine;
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
        tonic::Code::Internal => "INTERNAL",
        _ => "UNKNOWN",
    }
}

/// Runs a unary handler with a span and metrics.
async fn unary<T>(
    method: &'static str,
    f: impl Future<Output = Result<T, ServiceError>>,
) -> Result<Response<T>, Status> {
    let started = Instant::now();
    let result = f.instrument(info_span!("request", protocol = "grpc", method)).await;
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
    ) -> Result<pb::TrackResponse, ServiceError> {
        if !request.scene_id.is_empty() && !bound.is_empty() && request.scene_id != bound {
            return Err(ServiceError::invalid(
                "scene_id",
                format!("this stream is bound to scene '{bound}', not '{}'", request.scene_id),
            ));
        }
        let id = if request.scene_id.is_empty() { bound.to_string() } else { request.scene_id.clone() };
        let (spec, measurement, predict) = convert::track_parts(request);
        let out = self.engine.update_scene(&id, spec.as_ref(), measurement, predict).await?;
        Ok(convert::update(&out, sequence))
    }
}

type TrackStream = Pin<Box<dyn Stream<Item = Result<pb::TrackResponse, Status>> + Send>>;

#[tonic::async_trait]
impl PredictionService for GrpcService {
    type TrackStream = TrackStream;

    async fn track(&self, request: Request<Streaming<pb::TrackRequest>>) -> Result<Response<TrackStream>, Status> {
        let peer = request.remote_addr().map(|a| a.to_string()).unwrap_or_default();
        let mut inbound = request.into_inner();
        let (tx, rx) = mpsc::channel(8);
        let service = self.clone();
        let mut shutdown = self.engine.shutdown_signal();
        let span = info_span!("track_stream", peer = %peer);
        tokio::spawn(
            async move {
                let mut bound = String::new();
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
                            // A message over the size limit or a broken client: the stream cannot go on.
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
                    let first_id = message.scene_id.clone();
                    let result = service.scene_message(message, &bound, sequence).await;
                    let response = match result {
                        Ok(r) => {
                            if bound.is_empty() {
                                bound = first_id;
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
        let request = request.into_inner();
        unary("UpdateScene", async {
            check_scene_id(&request.scene_id)?;
            self.scene_message(request, "", 0).await
        })
        .await
    }

    async fn predict(&self, request: Request<pb::PredictRequest>) -> Result<Response<pb::PredictResponse>, Status> {
        let request = request.into_inner();
        unary("Predict", async {
            let (model, out) = self.engine.predict(convert::one_off(request)).await?;
            Ok(pb::PredictResponse { prediction: Some(convert::prediction(&out, &model.layout)) })
        })
        .await
    }

    async fn open_scene(&self, request: Request<pb::OpenSceneRequest>) -> Result<Response<pb::SceneInfo>, Status> {
        let request = request.into_inner();
        unary("OpenScene", async {
            let spec = convert::scene_spec(request.options.unwrap_or_default());
            let view = self.engine.open_scene(&request.scene_id, &spec).await?;
            Ok(convert::scene_info(&view, true))
        })
        .await
    }

    async fn get_scene(&self, request: Request<pb::GetSceneRequest>) -> Result<Response<pb::SceneInfo>, Status> {
        let request = request.into_inner();
        unary("GetScene", async {
            let view = self.engine.scene(&request.scene_id)?;
            Ok(convert::scene_info(&view, true))
        })
        .await
    }

    async fn list_scenes(
        &self,
        _request: Request<pb::ListScenesRequest>,
    ) -> Result<Response<pb::ListScenesResponse>, Status> {
        unary("ListScenes", async {
            let scenes = self.engine.scenes().iter().map(|v| convert::scene_info(v, false)).collect();
            Ok(pb::ListScenesResponse { scenes })
        })
        .await
    }

    async fn close_scene(
        &self,
        request: Request<pb::CloseSceneRequest>,
    ) -> Result<Response<pb::CloseSceneResponse>, Status> {
        let request = request.into_inner();
        unary("CloseScene", async {
            self.engine.close_scene(&request.scene_id)?;
            Ok(pb::CloseSceneResponse { closed: true })
        })
        .await
    }

    async fn list_models(
        &self,
        _request: Request<pb::ListModelsRequest>,
    ) -> Result<Response<pb::ListModelsResponse>, Status> {
        unary("ListModels", async {
            let set = self.engine.models()?;
            Ok(convert::model_list(&set))
        })
        .await
    }

    async fn get_model(&self, request: Request<pb::GetModelRequest>) -> Result<Response<pb::ModelInfo>, Status> {
        let request = request.into_inner();
        unary("GetModel", async {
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
        _request: Request<pb::ReloadModelsRequest>,
    ) -> Result<Response<pb::ReloadModelsResponse>, Status> {
        unary("ReloadModels", async {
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
            Err(e) => {
                record_request("grpc", "auth", "UNAUTHENTICATED", std::time::Duration::ZERO);
                Err(status(&e))
            }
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
    Ok(tonic::service::Routes::new(InterceptedService::new(prediction, AuthInterceptor(auth.clone())))
        .add_service(InterceptedService::new(admin, AuthInterceptor(auth)))
        .add_service(health)
        .add_service(reflection_v1)
        .add_service(reflection_v1alpha))
}
