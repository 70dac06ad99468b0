//! Transport settings both ends share: TLS from PEM files, and HTTP/2 settings so that a whole gradient or
//! weight message moves in few frames.
//!
//! h2's defaults (16 KiB frames, 64 KiB–1 MiB windows) split one message into about 44 frames and make the
//! sender wait for window updates mid-message; what that cost a push is in BENCHMARKS.md.

use std::path::{Path, PathBuf};
use std::time::Duration;

use tonic::transport::{Certificate, ClientTlsConfig, Endpoint, Identity, Server, ServerTlsConfig};

/// Flow-control window of one stream: several whole messages.
pub const STREAM_WINDOW_BYTES: u32 = 8 * 1024 * 1024;
/// Flow-control window of one connection, shared by its streams (a push and the weight stream).
pub const CONNECTION_WINDOW_BYTES: u32 = 32 * 1024 * 1024;
/// Largest HTTP/2 frame either side accepts.
pub const MAX_FRAME_BYTES: u32 = 1024 * 1024;
/// Keep-alive pings, so that a peer that vanished without closing (a cut network) is noticed.
pub const KEEPALIVE_INTERVAL: Duration = Duration::from_secs(10);
/// How long a keep-alive ping may go unanswered before the connection is dropped.
pub const KEEPALIVE_TIMEOUT: Duration = Duration::from_secs(10);

/// A server builder with the project's HTTP/2 settings.
pub fn server() -> Server {
    Server::builder()
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(MAX_FRAME_BYTES)
        .http2_keepalive_interval(Some(KEEPALIVE_INTERVAL))
        .http2_keepalive_timeout(Some(KEEPALIVE_TIMEOUT))
        .tcp_nodelay(true)
}

/// A server's accepted connections with `TCP_NODELAY` set, as [`server`]'s `tcp_nodelay` would set them: tonic
/// ignores that setting for a listener of the caller's (`serve_with_incoming`), and without it Nagle's algorithm
/// holds a reply's last segment until the client's delayed ACK, about 40 ms on Linux (BENCHMARKS.md, "Where a
/// push waits").
pub fn incoming(listener: impl Into<tonic::transport::server::TcpIncoming>) -> tonic::transport::server::TcpIncoming {
    listener.into().with_nodelay(Some(true))
}

/// The project's HTTP/2 settings on a client endpoint.
pub fn tune(endpoint: Endpoint) -> Endpoint {
    endpoint
        .initial_stream_window_size(STREAM_WINDOW_BYTES)
        .initial_connection_window_size(CONNECTION_WINDOW_BYTES)
        .max_frame_size(MAX_FRAME_BYTES)
        .http2_keep_alive_interval(KEEPALIVE_INTERVAL)
        .keep_alive_timeout(KEEPALIVE_TIMEOUT)
        .keep_alive_while_idle(true)
        .tcp_nodelay(true)
}

/// Adds a shared-secret token to every request as `authorization: Bearer TOKEN` (what `learner serve
/// --token-file` checks); adds nothing without one.
#[derive(Debug, Clone)]
pub struct AuthToken(Option<tonic::metadata::AsciiMetadataValue>);

impl AuthToken {
    /// The interceptor for `token`; fails when the token holds characters gRPC metadata cannot carry.
    pub fn new(token: Option<&str>) -> Result<Self, tonic::metadata::errors::InvalidMetadataValue> {
        Ok(Self(token.map(|t| format!("Bearer {t}").parse()).transpose()?))
    }
}

impl tonic::service::Interceptor for AuthToken {
    fn call(&mut self, mut request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
        if let Some(value) = &self.0 {
            request.metadata_mut().insert("authorization", value.clone());
        }
        Ok(request)
    }
}

/// PEM files of a TLS client: the CA that signed the learner's certificate and, for mutual TLS, the client's own
/// certificate and key.
#[derive(Debug, Clone, Default, PartialEq, Eq)]
pub struct ClientTlsFiles {
    /// CA certificate(s) to verify the learner with; TLS is on when this is set.
    pub ca: Option<PathBuf>,
    /// Client certificate, for a learner that requires mutual TLS.
    pub cert: Option<PathBuf>,
    /// Client private key, with `cert`.
    pub key: Option<PathBuf>,
    /// The name to verify in the learner's certificate, when it differs from the address's host.
    pub domain: Option<String>,
}

/// What can be wrong with TLS settings.
#[derive(Debug, thiserror::Error)]
pub enum TlsError {
    /// A PEM file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// A certificate without its key, a key without its certificate, or either without a CA.
    #[error("{given} needs {missing} as well")]
    Incomplete {
        /// The option given.
        given: &'static str,
        /// The option it cannot go without.
        missing: &'static str,
    },
}

/// The command-line names of a certificate option and its key option, for [`TlsError::Incomplete`].
struct PairNames {
    cert: &'static str,
    key: &'static str,
}

fn read(path: &Path) -> Result<Vec<u8>, TlsError> {
    std::fs::read(path).map_err(|source| TlsError::Read { path: path.to_owned(), source })
}

fn identity(cert: Option<&Path>, key: Option<&Path>, names: PairNames) -> Result<Option<Identity>, TlsError> {
    match (cert, key) {
        (Some(cert), Some(key)) => Ok(Some(Identity::from_pem(read(cert)?, read(key)?))),
        (None, None) => Ok(None),
        (Some(_), None) => Err(TlsError::Incomplete { given: names.cert, missing: names.key }),
        (None, Some(_)) => Err(TlsError::Incomplete { given: names.key, missing: names.cert }),
    }
}

/// The client TLS config of these files, or `None` (plain HTTP/2) when no CA is given.
pub fn client_tls(files: &ClientTlsFiles) -> Result<Option<ClientTlsConfig>, TlsError> {
    let Some(ca) = &files.ca else {
        if files.cert.is_some() || files.key.is_some() {
            return Err(TlsError::Incomplete { given: "--tls-cert/--tls-key", missing: "--tls-ca" });
        }
        return Ok(None);
    };
    let mut config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(read(ca)?));
    if let Some(identity) =
        identity(files.cert.as_deref(), files.key.as_deref(), PairNames { cert: "--tls-cert", key: "--tls-key" })?
    {
        config = config.identity(identity);
    }
    if let Some(domain) = &files.domain {
        config = config.domain_name(domain.clone());
    }
    Ok(Some(config))
}

/// The server TLS config: the learner's certificate and key, and optionally the CA whose client certificates it
/// requires (mutual TLS).
pub fn server_tls(cert: &Path, key: &Path, client_ca: Option<&Path>) -> Result<ServerTlsConfig, TlsError> {
    let identity =
        identity(Some(cert), Some(key), PairNames { cert: "--tls-cert", key: "--tls-key" })?.expect("both given");
    let mut config = ServerTlsConfig::new().identity(identity);
    if let Some(ca) = client_ca {
        config = config.client_ca_root(Certificate::from_pem(read(ca)?));
    }
    Ok(config)
}

/// What is wrong with a token file.
#[derive(Debug, thiserror::Error)]
pub enum TokenError {
    /// It could not be read.
    #[error("cannot read token file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// What the OS said.
        source: std::io::Error,
    },
    /// It holds only whitespace.
    #[error("token file {0} is empty")]
    Empty(PathBuf),
    /// It holds characters gRPC metadata cannot carry.
    #[error("token file {0} holds characters other than printable ASCII (not allowed in gRPC metadata)")]
    NotAscii(PathBuf),
}

/// What keeps a text from being a token.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TokenProblem {
    /// Only whitespace.
    Empty,
    /// Characters other than printable ASCII, which gRPC metadata cannot carry.
    NotAscii,
}

/// The token a text holds: the text without surrounding whitespace, when that is printable ASCII and not empty.
pub fn parse_token(text: &str) -> Result<&str, TokenProblem> {
    let token = text.trim();
    if token.is_empty() {
        Err(TokenProblem::Empty)
    } else if !token.bytes().all(|b| b.is_ascii_graphic()) {
        Err(TokenProblem::NotAscii)
    } else {
        Ok(token)
    }
}

/// Reads a shared-secret token file: its content as [`parse_token`] takes it.
pub fn read_token(path: &Path) -> Result<String, TokenError> {
    let text = std::fs::read_to_string(path).map_err(|source| TokenError::Read { path: path.to_owned(), source })?;
    match parse_token(&text) {
        Ok(token) => Ok(token.to_owned()),
        Err(TokenProblem::Empty) => Err(TokenError::Empty(path.to_owned())),
        Err(TokenProblem::NotAscii) => Err(TokenError::NotAscii(path.to_owned())),
    }
}
