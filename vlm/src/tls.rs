//! The TLS settings of a client given `--ca-cert FILE`: the platform's and
//! the Mozilla roots plus the file's certificates, and a certificate of the
//! file presented by the server itself trusted as given.
//!
//! WebPKI refuses an end-entity certificate that says `CA:TRUE`, which is
//! what `openssl req -x509` makes by default; curl and Python's `ssl` accept
//! such a certificate when it is the trust anchor itself. So does this
//! client: when the server presents, byte for byte, a certificate of the
//! file and WebPKI's only objection is that it is a CA (or that it is its
//! own issuer), the certificate is trusted, its host name still checked.
//! Validity dates were checked by WebPKI before it got to that objection.

use std::sync::Arc;

use rustls::client::danger::{HandshakeSignatureValid, ServerCertVerified, ServerCertVerifier};
use rustls::client::WebPkiServerVerifier;
use rustls::pki_types::{CertificateDer, ServerName, UnixTime};
use rustls::{CertificateError, DigitallySignedStruct, RootCertStore, SignatureScheme};

use crate::VlmError;

/// A rustls client configuration that trusts `extra` (DER certificates of
/// a `--ca-cert` file) beside the platform's and the Mozilla roots.
pub(crate) fn client_config(
    extra: Vec<CertificateDer<'static>>,
) -> Result<rustls::ClientConfig, VlmError> {
    // ring is the provider of reqwest's rustls features; its post-quantum
    // key exchange is aws-lc-rs only, which this build does not bring in.
    #[allow(deprecated)]
    let provider = Arc::new(rustls::crypto::ring::default_provider());
    let mut roots = RootCertStore::empty();
    roots.extend(webpki_roots::TLS_SERVER_ROOTS.iter().cloned());
    // A platform root that does not parse is the platform's problem, not this request's.
    for c in rustls_native_certs::load_native_certs().certs {
        let _ = roots.add(c);
    }
    for c in &extra {
        roots.add(c.clone()).map_err(|e| {
            VlmError::Config(format!("a certificate of --ca-cert cannot be a root: {e}"))
        })?;
    }
    let inner = WebPkiServerVerifier::builder_with_provider(Arc::new(roots), provider.clone())
        .build()
        .map_err(|e| VlmError::Config(format!("cannot set up certificate verification: {e}")))?;
    let verifier = Arc::new(PinnedOrWebPki {
        inner,
        pinned: extra,
    });
    let mut config = rustls::ClientConfig::builder_with_provider(provider)
        .with_safe_default_protocol_versions()
        .map_err(|e| VlmError::Config(format!("cannot set up TLS: {e}")))?
        .dangerous()
        .with_custom_certificate_verifier(verifier)
        .with_no_client_auth();
    config.alpn_protocols = vec![b"h2".to_vec(), b"http/1.1".to_vec()];
    Ok(config)
}

/// WebPKI, and the certificates of the file trusted as given when the
/// server presents one of them.
#[derive(Debug)]
struct PinnedOrWebPki {
    inner: Arc<WebPkiServerVerifier>,
    pinned: Vec<CertificateDer<'static>>,
}

/// The objections WebPKI has to a self-signed certificate that is its own
/// trust anchor: that it is a CA, or (for some shapes) that its issuer is unknown.
fn only_self_signed(e: &rustls::Error) -> bool {
    match e {
        rustls::Error::InvalidCertificate(CertificateError::UnknownIssuer) => true,
        rustls::Error::InvalidCertificate(CertificateError::Other(o)) => {
            format!("{o:?}").contains("CaUsedAsEndEntity")
        }
        _ => false,
    }
}

impl ServerCertVerifier for PinnedOrWebPki {
    fn verify_server_cert(
        &self,
        end_entity: &CertificateDer<'_>,
        intermediates: &[CertificateDer<'_>],
        server_name: &ServerName<'_>,
        ocsp_response: &[u8],
        now: UnixTime,
    ) -> Result<ServerCertVerified, rustls::Error> {
        match self.inner.verify_server_cert(
            end_entity,
            intermediates,
            server_name,
            ocsp_response,
            now,
        ) {
            Ok(v) => Ok(v),
            Err(e)
                if only_self_signed(&e)
                    && self
                        .pinned
                        .iter()
                        .any(|p| p.as_ref() == end_entity.as_ref()) =>
            {
                let parsed = rustls::server::ParsedCertificate::try_from(end_entity)?;
                rustls::client::verify_server_name(&parsed, server_name)?;
                Ok(ServerCertVerified::assertion())
            }
            // A self-signed certificate that is not one of the file's: what
            // is wrong is that nobody trusts it, not that it says CA:TRUE.
            Err(e) if only_self_signed(&e) => Err(rustls::Error::InvalidCertificate(
                CertificateError::UnknownIssuer,
            )),
            Err(e) => Err(e),
        }
    }

    fn verify_tls12_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        self.inner.verify_tls12_signature(message, cert, dss)
    }

    fn verify_tls13_signature(
        &self,
        message: &[u8],
        cert: &CertificateDer<'_>,
        dss: &DigitallySignedStruct,
    ) -> Result<HandshakeSignatureValid, rustls::Error> {
        self.inner.verify_tls13_signature(message, cert, dss)
    }

    fn supported_verify_schemes(&self) -> Vec<SignatureScheme> {
        self.inner.supported_verify_schemes()
    }
}

/// The certificate error in an error's chain, if the failure was one.
pub(crate) fn certificate_error(e: &(dyn std::error::Error + 'static)) -> Option<String> {
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cur {
        if let Some(rustls::Error::InvalidCertificate(ce)) = c.downcast_ref::<rustls::Error>() {
            return Some(describe_certificate_error(ce));
        }
        if let Some(io) = c.downcast_ref::<std::io::Error>() {
            if let Some(inner) = io.get_ref() {
                if let Some(rustls::Error::InvalidCertificate(ce)) =
                    inner.downcast_ref::<rustls::Error>()
                {
                    return Some(describe_certificate_error(ce));
                }
            }
        }
        cur = c.source();
    }
    // Layers that keep only the text (an error converted to a string on
    // the way): rustls says "invalid peer certificate: REASON".
    let mut cur: Option<&(dyn std::error::Error + 'static)> = Some(e);
    while let Some(c) = cur {
        let text = c.to_string();
        if let Some(i) = text.find("invalid peer certificate") {
            let reason = &text[i..];
            return Some(
                if reason.contains("UnknownIssuer") || reason.contains("CaUsedAsEndEntity") {
                    describe_certificate_error(&CertificateError::UnknownIssuer)
                } else {
                    format!("the server's certificate is refused ({reason})")
                },
            );
        }
        cur = c.source();
    }
    None
}

fn describe_certificate_error(e: &CertificateError) -> String {
    match e {
        CertificateError::UnknownIssuer => {
            "the server's certificate is not trusted: neither it nor its issuer is among the trusted certificates".into()
        }
        CertificateError::Expired | CertificateError::ExpiredContext { .. } => {
            format!("the server's certificate has expired ({e})")
        }
        CertificateError::NotValidYet | CertificateError::NotValidYetContext { .. } => {
            format!("the server's certificate is not valid yet ({e})")
        }
        CertificateError::NotValidForName | CertificateError::NotValidForNameContext { .. } => {
            format!("the server's certificate is for another host name ({e})")
        }
        CertificateError::Other(o) if format!("{o:?}").contains("CaUsedAsEndEntity") => {
            "the server's certificate is a CA certificate used as an end-entity certificate".into()
        }
        other => format!("the server's certificate is refused: {other}"),
    }
}
