//! Optional bearer-token authentication, shared by the gRPC interceptor and the
//! HTTP middleware. Off unless a token is configured. Health, readiness and
//! metrics stay open so probes and scrapers need no secret.

use super::error::{ErrorKind, ServiceError};

/// The expected token, if any.
#[derive(Clone, Default)]
pub struct BearerAuth {
    token: Option<Vec<u8>>,
}

impl std::fmt::Debug for BearerAuth {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("BearerAuth").field("enabled", &self.token.is_some()).finish()
    }
}

impl BearerAuth {
    /// Authentication with `token`, or none for `None` (an empty token is refused by the caller).
    pub fn new(token: Option<String>) -> Self {
        Self { token: token.map(String::into_bytes) }
    }

    /// Whether a token is required.
    pub fn enabled(&self) -> bool {
        self.token.is_some()
    }

    /// Checks an `authorization` header value (`Bearer <token>`).
    pub fn check(&self, header: Option<&[u8]>) -> Result<(), ServiceError> {
        let Some(expected) = &self.token else {
            return Ok(());
        };
        let unauth = |m: &str| ServiceError::new(ErrorKind::Unauthenticated, m);
        let header = header.ok_or_else(|| unauth("missing 'authorization: Bearer <token>' header"))?;
        let Some(given) = header.strip_prefix(b"Bearer ").or_else(|| header.strip_prefix(b"bearer ")) else {
            return Err(unauth("the authorization header must be 'Bearer <token>'"));
        };
        if constant_time_eq(given, expected) { Ok(()) } else { Err(unauth("invalid bearer token")) }
    }
}

/// Compares without an early exit, so the time does not reveal the matching prefix length.
fn constant_time_eq(a: &[u8], b: &[u8]) -> bool {
    let mut diff = a.len() ^ b.len();
    for (i, x) in a.iter().enumerate() {
        diff |= usize::from(x ^ b.get(i % b.len().max(1)).copied().unwrap_or(0));
    }
    diff == 0
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn checks_the_bearer_token() {
        let open = BearerAuth::new(None);
        assert!(open.check(None).is_ok());
        let auth = BearerAuth::new(Some("s3cret".into()));
        assert!(auth.check(Some(b"Bearer s3cret")).is_ok());
        for bad in [None, Some(&b"Bearer s3cre"[..]), Some(b"Bearer s3cret!"), Some(b"Basic s3cret"), Some(b"")] {
            assert_eq!(auth.check(bad).unwrap_err().kind, ErrorKind::Unauthenticated, "{bad:?}");
        }
        assert!(!constant_time_eq(b"", b"x") && constant_time_eq(b"ab", b"ab"));
    }
}
