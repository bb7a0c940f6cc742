//! `/v1/tokens` (admin): create, list and revoke API tokens, as `terrasense token` does on the
//! host. A token's secret is in the creation answer only; lists show ids, scopes and dates.
//! Revoked and expired tokens are a 401 at once: every request looks its token up.
//!
//! `GET /v1/auth` needs no token: it tells a client (the dashboard) whether the service asks
//! for one and what the presented one may do, so that a page can ask for a token before its
//! first call fails and hide what the token's scopes do not allow.

use axum::extract::{Path, State};
use axum::http::{HeaderMap, Method, StatusCode};
use axum::routing::on;
use serde::{Deserialize, Serialize};

use super::auth::{bearer_of, Admin, Authorized};
use super::limits::Compute;
use super::{ApiError, AppJson, BodyKind, Location, RouteSpec};
use crate::service::{AppState, AuthMode};
use crate::store::tokens::{
    create_token_expiring, list_tokens, lookup_token, revoke_token, Scope, TokenInfo,
    MAX_EXPIRES_IN_DAYS,
};

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::POST,
        path: "/v1/tokens",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, create),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/tokens",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, list),
    },
    RouteSpec {
        method: Method::DELETE,
        path: "/v1/tokens/{id}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, revoke),
    },
    RouteSpec {
        method: Method::GET,
        path: "/v1/auth",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, whoami),
    },
];

/// `GET /v1/auth`: the service's auth mode and the presented token's standing.
#[derive(Debug, Serialize)]
struct AuthView {
    /// `on` or `off` (`--auth`).
    auth: &'static str,
    /// `valid`, `invalid` (unknown, revoked or expired), `absent`, or `ignored` (auth is off).
    token: &'static str,
    /// What calls are allowed: the token's scopes, every scope when auth is off.
    scopes: Vec<&'static str>,
}

async fn whoami(
    State(state): State<AppState>,
    headers: HeaderMap,
) -> Result<AppJson<AuthView>, ApiError> {
    let names = |scopes: &[Scope]| scopes.iter().map(|s| s.as_str()).collect();
    let presented = bearer_of(&headers);
    let view = match (state.auth, presented) {
        (AuthMode::Off, presented) => AuthView {
            auth: "off",
            token: if presented.is_some() {
                "ignored"
            } else {
                "absent"
            },
            scopes: names(&Scope::ALL),
        },
        (AuthMode::On, None) => AuthView {
            auth: "on",
            token: "absent",
            scopes: Vec::new(),
        },
        (AuthMode::On, Some(secret)) => {
            let scopes = lookup_token(&state.db, secret).await?;
            AuthView {
                auth: "on",
                token: if scopes.is_some() { "valid" } else { "invalid" },
                scopes: scopes.as_deref().map(names).unwrap_or_default(),
            }
        }
    };
    Ok(AppJson(view))
}

#[derive(Debug, Deserialize)]
#[serde(deny_unknown_fields)]
struct CreateToken {
    scopes: Vec<String>,
    /// Whole days from now; absent: never expires.
    expires_in_days: Option<u32>,
}

#[derive(Debug, Serialize)]
struct Created {
    id: String,
    /// Shown only in this answer; the service keeps its SHA-256.
    token: String,
    scopes: Vec<&'static str>,
    expires_at: Option<String>,
}

#[derive(Debug, Serialize)]
struct TokenList {
    items: Vec<TokenInfo>,
}

fn check(request: &CreateToken) -> Result<Vec<Scope>, ApiError> {
    let mut scopes = Vec::new();
    for (i, name) in request.scopes.iter().enumerate() {
        let scope: Scope = name
            .parse()
            .map_err(|e: crate::store::tokens::UnknownScope| {
                ApiError::unprocessable(
                    "invalid-token-request",
                    e.to_string(),
                    Location::field(format!("scopes[{i}]")),
                )
            })?;
        if !scopes.contains(&scope) {
            scopes.push(scope);
        }
    }
    if scopes.is_empty() {
        return Err(ApiError::unprocessable(
            "invalid-token-request",
            "scopes names no scope; give one or more of upload, read, admin",
            Location::field("scopes"),
        ));
    }
    if let Some(days) = request.expires_in_days {
        if !(1..=MAX_EXPIRES_IN_DAYS).contains(&days) {
            return Err(ApiError::unprocessable(
                "invalid-token-request",
                format!("expires_in_days must be in [1, {MAX_EXPIRES_IN_DAYS}], found {days}"),
                Location::field("expires_in_days"),
            ));
        }
    }
    Ok(scopes)
}

async fn create(
    _: Authorized<Admin>,
    State(state): State<AppState>,
    AppJson(request): AppJson<CreateToken>,
) -> Result<(StatusCode, AppJson<Created>), ApiError> {
    let scopes = check(&request)?;
    let token = create_token_expiring(&state.db, &scopes, request.expires_in_days).await?;
    Ok((
        StatusCode::CREATED,
        AppJson(Created {
            id: token.id,
            token: token.secret,
            scopes: token.scopes.iter().map(|s| s.as_str()).collect(),
            expires_at: token.expires_at,
        }),
    ))
}

async fn list(
    _: Authorized<Admin>,
    State(state): State<AppState>,
) -> Result<AppJson<TokenList>, ApiError> {
    Ok(AppJson(TokenList {
        items: list_tokens(&state.db).await?,
    }))
}

/// 204 once revoked (again: still 204, the first revocation time kept); 404 for no such id.
async fn revoke(
    _: Authorized<Admin>,
    State(state): State<AppState>,
    Path(id): Path<String>,
) -> Result<StatusCode, ApiError> {
    if revoke_token(&state.db, &id).await? {
        Ok(StatusCode::NO_CONTENT)
    } else {
        Err(ApiError::NotFound { kind: "token", id })
    }
}
