//! The dashboard: the service's own web pages, static files compiled into the binary (so
//! `serve` alone is enough, and no Node toolchain runs at build time). The pages are a small
//! single-page app in plain ES modules (`dashboard/` at the crate root) that calls only the
//! public `/v1` API, with the tab's token when auth is on.
//!
//! The files themselves need no token: they hold nothing but code, and a page must load before
//! it can ask for one. Every call they make is authorised as any other client's.
//!
//! For work on the pages, `TERRASENSE_DASHBOARD_DIR=dashboard` serves the same files from that
//! folder, read at each request, so that an edit needs a reload instead of a rebuild.

use std::borrow::Cow;

use axum::extract::Path;
use axum::http::{header, HeaderValue, Method};
use axum::response::{IntoResponse, Response};
use axum::routing::on;

use super::limits::Compute;
use super::{ApiError, BodyKind, RouteSpec};

pub const ROUTES: &[RouteSpec] = &[
    RouteSpec {
        method: Method::GET,
        path: "/",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, index),
    },
    RouteSpec {
        method: Method::GET,
        path: "/dashboard/{file}",
        body: BodyKind::Small,
        compute: Compute::Light,
        handler: |f| on(f, asset),
    },
];

/// One embedded file: its name under `/dashboard/`, media type and bytes.
struct Asset {
    name: &'static str,
    content_type: &'static str,
    bytes: &'static [u8],
}

macro_rules! asset {
    ($name:literal, $type:expr) => {
        Asset {
            name: $name,
            content_type: $type,
            bytes: include_bytes!(concat!("../../dashboard/", $name)),
        }
    };
}

const JS: &str = "text/javascript; charset=utf-8";

/// Every file of the dashboard; a file not listed here is not served (and cannot be: the
/// names are fixed at compile time, so no request path reaches the file system).
const ASSETS: &[Asset] = &[
    asset!("index.html", "text/html; charset=utf-8"),
    asset!("style.css", "text/css; charset=utf-8"),
    asset!("app.js", JS),
    asset!("api.js", JS),
    asset!("ui.js", JS),
    asset!("fleet.js", JS),
    asset!("jobs.js", JS),
    asset!("map.js", JS),
    asset!("recording.js", JS),
    asset!("clustering.js", JS),
    asset!("scatter.js", JS),
    asset!("models.js", JS),
    asset!("plot.js", JS),
];

/// The pages load scripts, styles and images only from this service, and images (fetched
/// with the token, then shown) from blob URLs.
const CSP: &str = "default-src 'self'; img-src 'self' blob: data:; media-src 'self' blob:; \
                   connect-src 'self'; style-src 'self'; script-src 'self'; object-src 'none'; \
                   frame-ancestors 'none'; base-uri 'none'; form-action 'none'";

fn find(name: &str) -> Option<&'static Asset> {
    ASSETS.iter().find(|a| a.name == name)
}

/// The folder of `TERRASENSE_DASHBOARD_DIR`, when set.
const DEV_DIR_ENV: &str = "TERRASENSE_DASHBOARD_DIR";

/// The asset's bytes: embedded, or from the development folder. Only listed names get here,
/// so the folder is never read by a request's own path.
async fn bytes_of(asset: &'static Asset) -> Result<Cow<'static, [u8]>, ApiError> {
    let Some(dir) = std::env::var_os(DEV_DIR_ENV) else {
        return Ok(Cow::Borrowed(asset.bytes));
    };
    let path = std::path::Path::new(&dir).join(asset.name);
    tokio::fs::read(&path)
        .await
        .map(Cow::Owned)
        .map_err(|source| {
            ApiError::from(crate::store::StoreError::Io {
                path: path.display().to_string(),
                source,
            })
        })
}

fn serve(asset: &'static Asset, bytes: Cow<'static, [u8]>) -> Response {
    (
        [
            (
                header::CONTENT_TYPE,
                HeaderValue::from_static(asset.content_type),
            ),
            // The files change with the binary; revalidating is cheap on loopback and keeps a
            // browser from mixing two versions' modules after an upgrade.
            (header::CACHE_CONTROL, HeaderValue::from_static("no-cache")),
            (
                header::CONTENT_SECURITY_POLICY,
                HeaderValue::from_static(CSP),
            ),
            (
                header::X_CONTENT_TYPE_OPTIONS,
                HeaderValue::from_static("nosniff"),
            ),
        ],
        bytes,
    )
        .into_response()
}

/// The single page; its `#/...` fragment chooses the view.
async fn index() -> Result<Response, ApiError> {
    asset_named("index.html").await
}

async fn asset(Path(file): Path<String>) -> Result<Response, ApiError> {
    asset_named(&file).await
}

async fn asset_named(name: &str) -> Result<Response, ApiError> {
    let asset = find(name).ok_or_else(|| ApiError::NotFound {
        kind: "dashboard file",
        id: name.to_string(),
    })?;
    Ok(serve(asset, bytes_of(asset).await?))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_asset_is_found_by_its_name_and_nothing_else_is() {
        for asset in ASSETS {
            assert!(find(asset.name).is_some(), "{}", asset.name);
            assert!(!asset.bytes.is_empty(), "{} is empty", asset.name);
        }
        for name in ["", "../Cargo.toml", "index.html/", "INDEX.HTML", "nope.js"] {
            assert!(find(name).is_none(), "{name:?}");
        }
    }

    #[test]
    fn the_page_loads_only_listed_modules() {
        // A module imported by the page but missing from ASSETS would 404 in the browser.
        let sources = ASSETS
            .iter()
            .filter(|a| a.content_type == JS || a.name == "index.html")
            .map(|a| std::str::from_utf8(a.bytes).unwrap_or(""));
        for source in sources {
            for prefix in ["\"./", "\"/dashboard/"] {
                for (start, _) in source.match_indices(prefix) {
                    let rest = &source[start + prefix.len()..];
                    let name = &rest[..rest.find('"').unwrap_or(0)];
                    if name.ends_with(".js") || name.ends_with(".css") {
                        assert!(find(name).is_some(), "{name} is imported but not embedded");
                    }
                }
            }
        }
    }
}
