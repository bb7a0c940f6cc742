//! Bearer-token authorisation: `Authorization: Bearer <token>`, looked up by its SHA-256.
//! Handlers name the scope they need in their signature, e.g. `_: Authorized<Read>`:
//! no or an unknown token is a 401 (with `WWW-Authenticate`), a token without the scope a 403.

use std::marker::PhantomData;

use axum::extract::FromRequestParts;
use axum::http::header::AUTHORIZATION;
use axum::http::request::Parts;
use axum::http::HeaderMap;

use super::error::ApiError;
use crate::service::{AppState, AuthMode};
use crate::store::tokens::{lookup_token, Scope};

/// A scope named at the type level, so that a handler's signature shows what it needs.
pub trait ScopeMarker: Send + Sync + 'static {
    const SCOPE: Scope;
}

/// `POST /v1/recordings`.
pub struct Upload;
/// The `GET`s.
pub struct Read;
/// Datasets, jobs and deletes.
pub struct Admin;

impl ScopeMarker for Upload {
    const SCOPE: Scope = Scope::Upload;
}
impl ScopeMarker for Read {
    const SCOPE: Scope = Scope::Read;
}
impl ScopeMarker for Admin {
    const SCOPE: Scope = Scope::Admin;
}

/// Proof that the request carries a token with scope `S` (or that auth is off).
#[derive(Debug)]
pub struct Authorized<S>(PhantomData<S>);

/// The token of an `Authorization: Bearer` header, when well formed.
fn bearer_token(parts: &Parts) -> Option<&str> {
    bearer_of(&parts.headers)
}

/// The token of the headers' `Authorization: Bearer`, when well formed.
pub(super) fn bearer_of(headers: &HeaderMap) -> Option<&str> {
    let value = headers.get(AUTHORIZATION)?.to_str().ok()?;
    let (scheme, token) = value.split_once(' ')?;
    let token = token.trim();
    (scheme.eq_ignore_ascii_case("bearer") && !token.is_empty()).then_some(token)
}

impl<S: ScopeMarker> FromRequestParts<AppState> for Authorized<S> {
    type Rejection = ApiError;

    async fn from_request_parts(parts: &mut Parts, state: &AppState) -> Result<Self, ApiError> {
        match state.auth {
            AuthMode::Off => return Ok(Self(PhantomData)),
            AuthMode::On => {}
        }
        let token = bearer_token(parts).ok_or(ApiError::Unauthenticated)?;
        let scopes = lookup_token(&state.db, token)
            .await?
            .ok_or(ApiError::Unauthenticated)?;
        if scopes.contains(&S::SCOPE) {
            Ok(Self(PhantomData))
        } else {
            Err(ApiError::MissingScope(S::SCOPE))
        }
    }
}
