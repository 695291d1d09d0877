//! The bearer-token check every ciql.v1 call (and reflection) passes; health stays open so
//! that orchestrators can probe without a secret. Comparison is constant-time.
use std::sync::Arc;

use subtle::ConstantTimeEq;
use tonic::{Request, Status};

use crate::error::Error;

#[derive(Clone, Default)]
pub struct Auth {
    token: Option<Arc<[u8]>>,
}

impl Auth {
    pub fn new(token: Option<String>) -> Self {
        Self { token: token.map(|t| Arc::from(t.into_bytes())) }
    }
}

impl tonic::service::Interceptor for Auth {
    fn call(&mut self, request: Request<()>) -> Result<Request<()>, Status> {
        let Some(token) = &self.token else { return Ok(request) };
        let header = request.metadata().get("authorization").ok_or_else(|| {
            Error::Unauthenticated(
                "missing token: send the metadata `authorization: Bearer TOKEN`".into(),
            )
        })?;
        let presented = header.to_str().ok().and_then(bearer).ok_or_else(|| {
            Error::Unauthenticated("the authorization metadata is not `Bearer TOKEN`".into())
        })?;
        if bool::from(presented.as_bytes().ct_eq(token)) {
            Ok(request)
        } else {
            Err(Error::Unauthenticated("invalid token".into()).into())
        }
    }
}

/// The token of an `Authorization` value in the Bearer scheme, whose name is
/// case-insensitive (RFC 7235 section 2.1; RFC 6750): `Bearer T`, `bearer T`, `BEARER  T`.
fn bearer(value: &str) -> Option<&str> {
    let (scheme, token) = value.split_once(' ')?;
    let token = token.trim_start_matches(' ');
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

#[cfg(test)]
mod tests {
    use super::*;
    use tonic::service::Interceptor;

    fn call(auth: &mut Auth, header: Option<&str>) -> Result<(), tonic::Code> {
        let mut r = Request::new(());
        if let Some(h) = header {
            r.metadata_mut().insert("authorization", h.parse().unwrap());
        }
        auth.call(r).map(|_| ()).map_err(|s| s.code())
    }

    #[test]
    fn only_the_right_bearer_token_passes() {
        let mut auth = Auth::new(Some("s3cret".into()));
        assert_eq!(call(&mut auth, Some("Bearer s3cret")), Ok(()));
        assert_eq!(call(&mut auth, Some("bearer s3cret")), Ok(()));
        assert_eq!(call(&mut auth, Some("BEARER  s3cret")), Ok(()));
        assert_eq!(call(&mut auth, Some("Basic s3cret")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut auth, Some("Bearer ")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut auth, Some("Bearer s3cre")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut auth, Some("s3cret")), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut auth, None), Err(tonic::Code::Unauthenticated));
        assert_eq!(call(&mut Auth::new(None), None), Ok(()));
    }
}
