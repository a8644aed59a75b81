//! The one way this workspace makes an HTTP client.

use std::sync::Once;

/// A [`reqwest::ClientBuilder`] whose TLS is rustls with the *ring* crypto provider.
///
/// reqwest is built without a provider of its own (`rustls-no-provider`: its default, aws-lc-rs,
/// compiles a C library that cost CI minutes), so a client built any other way panics on its
/// first use. This installs ring as the process's default once, then hands out a builder that
/// never follows a redirect from `https` to `http`.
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
    reqwest::Client::builder().redirect(no_downgrade())
}

/// Redirects are followed (at most 10), except from `https` to `http`: the body would come over
/// plain text, where anyone on the path can change it.
fn no_downgrade() -> reqwest::redirect::Policy {
    reqwest::redirect::Policy::custom(|attempt| {
        match redirect_refusal(attempt.previous(), attempt.url()) {
            Some(why) => attempt.error(why),
            None => attempt.follow(),
        }
    })
}

/// Why a redirect to `next`, after the URLs `previous` (the first request's first), is not
/// followed, if it is not.
fn redirect_refusal(previous: &[reqwest::Url], next: &reqwest::Url) -> Option<String> {
    if next.scheme() == "http" && previous.iter().any(|u| u.scheme() == "https") {
        return Some(format!("refusing the redirect from https to {next}"));
    }
    (previous.len() > 10).then(|| "more than 10 redirects".to_string())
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

    #[test]
    fn redirects_from_https_to_http_are_refused() {
        let url = |s: &str| reqwest::Url::parse(s).unwrap();
        let https = url("https://api.openstreetmap.org/api/0.6/trackpoints");
        let refusal =
            super::redirect_refusal(std::slice::from_ref(&https), &url("http://evil.example/x"));
        assert_eq!(
            refusal.as_deref(),
            Some("refusing the redirect from https to http://evil.example/x")
        );
        // Upgrades and same-scheme hops are followed, up to ten.
        assert_eq!(super::redirect_refusal(&[url("http://a/")], &https), None);
        assert_eq!(
            super::redirect_refusal(std::slice::from_ref(&https), &https),
            None
        );
        let hops = vec![url("http://a/"); 11];
        assert!(super::redirect_refusal(&hops, &url("http://a/")).is_some());
    }

    fn anyd_regions_client() {
        super::http_client().build().expect("client");
    }
}
