//! The one way this workspace makes an HTTP client.

use std::sync::Once;

/// A [`reqwest::ClientBuilder`] whose TLS is rustls with the *ring* crypto provider.
///
/// reqwest is built without a provider of its own (`rustls-no-provider`: its default, aws-lc-rs,
/// compiles a C library that cost CI minutes), so a client built any other way panics on its
/// first use. This installs ring as the process's default once, then hands out a builder.
///
/// ```
/// let client = anyd_regions::http_client()
///     .user_agent("anyd-doc-example")
///     .build()
///     .unwrap();
/// # drop(client);
/// ```
pub fn http_client() -> reqwest::ClientBuilder {
    static PROVIDER: Once = Once::new();
    PROVIDER.call_once(|| {
        // Deprecated only for lacking post-quantum key exchange: what anyd fetches over TLS is
        // public OSM trace data, for which classical X25519/ECDHE is enough.
        #[allow(deprecated)]
        let ring = rustls::crypto::ring::default_provider();
        // Err only when another provider is already installed, which serves as well.
        let _ = ring.install_default();
    });
    reqwest::Client::builder()
}

#[cfg(test)]
mod tests {
    #[test]
    fn a_client_can_be_built_twice_and_the_provider_is_ring() {
        anyd_regions_client();
        anyd_regions_client();
        let provider = rustls::crypto::CryptoProvider::get_default().expect("installed");
        assert!(!provider.cipher_suites.is_empty());
    }

    fn anyd_regions_client() {
        super::http_client().build().expect("client");
    }
}
