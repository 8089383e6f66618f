//! `tcps://`: qi messaging over TLS (NAOqi 2.9, port 9503).
//!
//! Robots present self-signed certificates, so trust is by pinning the
//! certificate's SHA-256 fingerprint (or, knowingly, by accepting any); the
//! handshake's signature is still checked against the certificate's key.

use std::io::{Read, Write};
use std::net::TcpStream;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::crypto::CryptoProvider;
use rustls::pki_types::{CertificateDer, ServerName, UnixTime};
use rustls::{ClientConfig, ClientConnection, DigitallySignedStruct, SignatureScheme, StreamOwned};

use crate::session::{Endpoint, TlsTrust};

/// A TLS stream shared by the reader thread and the writers.
pub type Shared = Arc<Mutex<StreamOwned<ClientConnection, TcpStream>>>;

/// The SHA-256 fingerprint of a certificate, lowercase hex.
pub fn fingerprint(der: &[u8]) -> String {
    ring::digest::digest(&ring::digest::SHA256, der)
        .as_ref()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect()
}

fn normalise(f: &str) -> String {
    f.chars()
        .filter(|c| c.is_ascii_hexdigit())
        .map(|c| c.to_ascii_lowercase())
        .collect()
}

#[derive(Debug)]
struct Pinned {
    trust: TlsTrust,
    provider: Arc<CryptoProvider>,
}

impl ServerCertVerifier for Pinned {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        _intermediates: &[CertificateDer<'_>],
        _server_name: &ServerName<'_>,
        _ocsp_response: &[u8],
        _now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        let got = fingerprint(end_entity.as_ref());
        match &self.trust.fingerprint {
            Some(want) if normalise(want) == got => Ok(ServerCertVerified::assertion()),
            Some(want) => Err(rustls::Error::General(format!(
                "the certificate's SHA-256 fingerprint is {got}, not the pinned {}: another machine, or the robot's certificate changed",
                normalise(want)
            ))),
            None if self.trust.insecure => Ok(ServerCertVerified::assertion()),
            None => Err(rustls::Error::General(format!(
                "the robot's certificate (SHA-256 {got}) is not trusted: pin it with pepper.tls_fingerprint = \"{got}\" after checking it is your robot's, or set pepper.tls_insecure = true"
            ))),
        }
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls12_signature(
            message,
            cert,
            dss,
            &self.provider.signature_verification_algorithms,
        )
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        rustls::crypto::verify_tls13_signature(
            message,
            cert,
            dss,
            &self.provider.signature_verification_algorithms,
        )
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.provider
            .signature_verification_algorithms
            .supported_schemes()
    }
}

/// Completes a TLS handshake over `tcp`; afterwards reads poll (a short
/// socket timeout) so that writers can take turns with the reader.
pub fn connect(
    ep: &Endpoint,
    mut tcp: TcpStream,
    trust: &TlsTrust,
    timeout: Duration,
) -> Result<Shared, String> {
    // ring rather than aws-lc-rs: no C/CMake toolchain to build, and a
    // robot's link needs no post-quantum key exchange.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let config = ClientConfig::builder_with_provider(provider.clone())
        .with_safe_default_protocol_versions()
        .map_err(|e| e.to_string())?
        .dangerous()
        .with_custom_certificate_verifier(Arc::new(Pinned {
            trust: trust.clone(),
            provider,
        }))
        .with_no_client_auth();
    let name = ServerName::try_from(ep.host.clone()).map_err(|e| format!("TLS name: {e}"))?;
    let mut conn = ClientConnection::new(Arc::new(config), name).map_err(|e| e.to_string())?;
    tcp.set_read_timeout(Some(timeout))
        .map_err(|e| e.to_string())?;
    while conn.is_handshaking() {
        conn.complete_io(&mut tcp)
            .map_err(|e| format!("TLS handshake: {e}"))?;
    }
    tcp.set_read_timeout(Some(Duration::from_millis(2)))
        .map_err(|e| e.to_string())?;
    Ok(Arc::new(Mutex::new(StreamOwned::new(conn, tcp))))
}

/// One read for the reader thread (may time out: nothing came yet).
pub fn read(s: &Shared, buf: &mut [u8]) -> std::io::Result<usize> {
    s.lock().expect("lock").read(buf)
}

/// The writing half.
pub struct Writer(pub Shared);

impl Write for Writer {
    fn write(&mut self, buf: &[u8]) -> std::io::Result<usize> {
        self.0.lock().expect("lock").write(buf)
    }

    fn flush(&mut self) -> std::io::Result<()> {
        self.0.lock().expect("lock").flush()
    }
}
