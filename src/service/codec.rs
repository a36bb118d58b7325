//! The gRPC codec of the generated `gantrack.v1` services: prost encoding, with
//! one change in decoding. tonic's prost codec answers a message that does not
//! decode with INTERNAL, which reads as a server fault (and counted as one in
//! the metrics); a request that does not decode is the client's mistake, so this
//! codec answers INVALID_ARGUMENT and names the message type. The generated
//! clients share the codec: an undecodable *response* stays INTERNAL.
//!
//! Selected in `build.rs` (`codec_path`).

use std::marker::PhantomData;

use prost::Message;
use tonic::Status;
use tonic::codec::{BufferSettings, Codec, DecodeBuf, Decoder};
use tonic_prost::{ProstDecoder, ProstEncoder};

/// prost encoding with client-error decoding failures (see the module docs).
#[derive(Debug, Clone)]
pub struct WireCodec<T, U> {
    _pd: PhantomData<(T, U)>,
}

impl<T, U> Default for WireCodec<T, U> {
    fn default() -> Self {
        Self { _pd: PhantomData }
    }
}

impl<T, U> Codec for WireCodec<T, U>
where
    T: Message + Send + 'static,
    U: Message + Default + Send + 'static,
{
    type Encode = T;
    type Decode = U;
    type Encoder = ProstEncoder<T>;
    type Decoder = WireDecoder<U>;

    fn encoder(&mut self) -> Self::Encoder {
        ProstEncoder::new(BufferSettings::default())
    }

    fn decoder(&mut self) -> Self::Decoder {
        WireDecoder { inner: ProstDecoder::new(BufferSettings::default()) }
    }
}

/// Decodes `U` with prost; see the module docs for the status of a failure.
#[derive(Debug, Clone)]
pub struct WireDecoder<U> {
    inner: ProstDecoder<U>,
}

/// The short name of a generated message type (`PredictRequest`).
fn message_name<U>() -> &'static str {
    let full = std::any::type_name::<U>();
    full.rsplit("::").next().unwrap_or(full)
}

/// The status for a message of type `name` that failed to decode with `status`:
/// INVALID_ARGUMENT for a request (every request message's name ends in
/// `Request`), the original status otherwise.
fn decode_failure(name: &str, status: Status) -> Status {
    if name.ends_with("Request") {
        Status::invalid_argument(format!("body: the {name} message does not decode: {}", status.message()))
    } else {
        status
    }
}

impl<U: Message + Default> Decoder for WireDecoder<U> {
    type Item = U;
    type Error = Status;

    fn decode(&mut self, buf: &mut DecodeBuf<'_>) -> Result<Option<U>, Status> {
        self.inner.decode(buf).map_err(|status| decode_failure(message_name::<U>(), status))
    }

    fn buffer_settings(&self) -> BufferSettings {
        self.inner.buffer_settings()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::service::pb;

    #[test]
    fn undecodable_requests_are_client_errors_and_responses_stay_internal() {
        assert_eq!(message_name::<pb::PredictRequest>(), "PredictRequest");
        let request = decode_failure(message_name::<pb::TrackRequest>(), Status::internal("buffer underflow"));
        assert_eq!(request.code(), tonic::Code::InvalidArgument);
        assert!(request.message().contains("TrackRequest") && request.message().contains("underflow"));
        let response = decode_failure(message_name::<pb::TrackResponse>(), Status::internal("x"));
        assert_eq!(response.code(), tonic::Code::Internal);
    }
}
