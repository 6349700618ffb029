//! A thin client over the generated `makegnn.v1.Matcher` stub, plus helpers that pack engine-style
//! slices into request messages.

pub use crate::service::proto;
use proto::matcher_client::MatcherClient;
use std::time::Duration;
use tonic::metadata::AsciiMetadataValue;
use tonic::transport::{Channel, ClientTlsConfig, Endpoint};
use tonic::{Request, Status, Streaming};

/// Largest message the client sends or accepts (the server has its own limit).
pub const CLIENT_MAX_MESSAGE_BYTES: usize = 64 << 20;

#[derive(Clone)]
pub struct Client {
    inner: MatcherClient<Channel>,
    authorization: Option<AsciiMetadataValue>,
}

impl std::fmt::Debug for Client {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("Client")
            .field("token", &self.authorization.as_ref().map(|_| "<redacted>"))
            .finish_non_exhaustive()
    }
}

/// How to reach a server that uses TLS and/or a bearer token.
#[derive(Clone, Default)]
pub struct ConnectOptions {
    /// TLS settings (CA to trust, client identity for mutual TLS, server name); the URI should
    /// then be `https://`.
    pub tls: Option<ClientTlsConfig>,
    /// Sent as `authorization: Bearer <token>` on every call.
    pub token: Option<String>,
}

impl std::fmt::Debug for ConnectOptions {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("ConnectOptions")
            .field("tls", &self.tls)
            .field("token", &self.token.as_ref().map(|_| "<redacted>"))
            .finish()
    }
}

/// Why [`Client::connect_with`] failed.
#[derive(Debug, thiserror::Error)]
pub enum ConnectError {
    #[error(transparent)]
    Transport(#[from] tonic::transport::Error),
    #[error("the token is not a valid header value")]
    Token,
    #[error(
        "TLS settings were given for `{0}`: use an https:// URI (tonic would connect in plaintext)"
    )]
    TlsNeedsHttps(String),
}

impl Client {
    /// Connect to `http://host:port`.
    pub async fn connect(uri: impl Into<String>) -> Result<Client, tonic::transport::Error> {
        let channel = Endpoint::from_shared(uri.into())?.connect().await?;
        Ok(Client::from_channel(channel))
    }

    /// Connect with TLS and/or a bearer token.
    pub async fn connect_with(
        uri: impl Into<String>,
        opts: ConnectOptions,
    ) -> Result<Client, ConnectError> {
        let uri = uri.into();
        let mut ep = Endpoint::from_shared(uri.clone())?;
        if let Some(tls) = opts.tls {
            if !uri.starts_with("https://") {
                return Err(ConnectError::TlsNeedsHttps(uri));
            }
            ep = ep.tls_config(tls)?;
        }
        let c = Client::from_channel(ep.connect().await?);
        match &opts.token {
            Some(t) => c.with_token(t),
            None => Ok(c),
        }
    }

    /// The same client, sending `authorization: Bearer <token>` on every call.
    pub fn with_token(mut self, token: &str) -> Result<Client, ConnectError> {
        let mut v = AsciiMetadataValue::try_from(format!("Bearer {token}"))
            .map_err(|_| ConnectError::Token)?;
        v.set_sensitive(true); // never HPACK-indexed, never printed
        self.authorization = Some(v);
        Ok(self)
    }

    pub fn from_channel(channel: Channel) -> Client {
        Client {
            inner: MatcherClient::new(channel)
                .max_decoding_message_size(CLIENT_MAX_MESSAGE_BYTES)
                .max_encoding_message_size(CLIENT_MAX_MESSAGE_BYTES),
            authorization: None,
        }
    }

    /// A request carrying this client's credentials.
    fn request<T>(&self, msg: T) -> Request<T> {
        let mut r = Request::new(msg);
        if let Some(v) = &self.authorization {
            r.metadata_mut().insert("authorization", v.clone());
        }
        r
    }

    /// The generated stub, for anything this wrapper does not cover (calls made through it do
    /// not carry the bearer token).
    pub fn inner(&mut self) -> &mut MatcherClient<Channel> {
        &mut self.inner
    }

    /// Match one pair.
    pub async fn match_pair(
        &mut self,
        req: proto::MatchRequest,
    ) -> Result<proto::MatchResponse, Status> {
        let r = self.request(req);
        Ok(self.inner.r#match(r).await?.into_inner())
    }

    /// Match one pair with a deadline (sent as `grpc-timeout`; the server answers
    /// DEADLINE_EXCEEDED when it cannot finish in time).
    pub async fn match_pair_with_timeout(
        &mut self,
        req: proto::MatchRequest,
        timeout: Duration,
    ) -> Result<proto::MatchResponse, Status> {
        let mut r = self.request(req);
        r.set_timeout(timeout);
        Ok(self.inner.r#match(r).await?.into_inner())
    }

    /// Send many pairs over one stream; answers arrive as they finish, each with its id.
    pub async fn match_stream(
        &mut self,
        requests: impl tokio_stream::Stream<Item = proto::MatchRequest> + Send + 'static,
    ) -> Result<Streaming<proto::MatchStreamResponse>, Status> {
        let r = self.request(requests);
        Ok(self.inner.match_stream(r).await?.into_inner())
    }

    /// Match one query against several references in one call (`MatchOneToMany`): results in
    /// reference order, each as `match_pair` would return it.
    pub async fn match_one_to_many(
        &mut self,
        req: proto::OneToManyRequest,
    ) -> Result<proto::OneToManyResponse, Status> {
        let r = self.request(req);
        Ok(self.inner.match_one_to_many(r).await?.into_inner())
    }

    pub async fn model_info(&mut self) -> Result<proto::ModelInfo, Status> {
        let r = self.request(proto::GetModelInfoRequest {});
        Ok(self.inner.get_model_info(r).await?.into_inner())
    }
}

/// An image with float32 descriptors (`descriptors` is n x D row-major).
pub fn image_f32(
    keypoints: &[f32],
    descriptors: &[f32],
    scores: Option<&[f32]>,
    width: f32,
    height: f32,
) -> proto::Image {
    let bytes: Vec<u8> = descriptors.iter().flat_map(|v| v.to_le_bytes()).collect();
    proto::Image {
        keypoints: keypoints.to_vec(),
        width,
        height,
        descriptors: Some(proto::image::Descriptors::F32Le(bytes)),
        scores: scores.map(<[f32]>::to_vec).unwrap_or_default(),
        ..Default::default()
    }
}

/// An image with float16 descriptors (half the bytes; values are rounded to f16).
pub fn image_f16(
    keypoints: &[f32],
    descriptors: &[f32],
    scores: Option<&[f32]>,
    width: f32,
    height: f32,
) -> proto::Image {
    let bytes: Vec<u8> = descriptors
        .iter()
        .flat_map(|&v| half::f16::from_f32(v).to_le_bytes())
        .collect();
    proto::Image {
        keypoints: keypoints.to_vec(),
        width,
        height,
        descriptors: Some(proto::image::Descriptors::F16Le(bytes)),
        scores: scores.map(<[f32]>::to_vec).unwrap_or_default(),
        ..Default::default()
    }
}

/// `img` with each keypoint's SIFT size (diameter, px, as OpenCV's `KeyPoint.size`) and
/// orientation (radians), the inputs of the weights file's geometric-consistency rescoring.
pub fn with_geometry(img: proto::Image, sizes: &[f32], orientations: &[f32]) -> proto::Image {
    proto::Image {
        sizes: sizes.to_vec(),
        orientations: orientations.to_vec(),
        ..img
    }
}
