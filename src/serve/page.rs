//! The page `vlloc serve` shows at `/`: one HTML file, its script and its style sheet,
//! embedded in the binary (no build step, nothing fetched from elsewhere at run time).
//!
//! Every asset goes out with a Content-Security-Policy that allows this server's own
//! scripts, styles, images and requests only (`default-src 'self'`, no inline script or
//! style, no frames, no forms, no plugins), so that even a description that somehow made it
//! into the page as markup could neither run nor load anything.
use super::http::Response;

/// The policy sent with the page and its assets.
pub const CSP: &str = "default-src 'self'; script-src 'self'; style-src 'self'; img-src 'self'; \
connect-src 'self'; object-src 'none'; base-uri 'none'; form-action 'none'; frame-ancestors 'none'";

const INDEX_HTML: &str = include_str!("page/index.html");
const APP_JS: &str = include_str!("page/app.js");
const APP_CSS: &str = include_str!("page/app.css");
const FAVICON: &str = include_str!("page/favicon.svg");

/// Whether `path` is one of the page's files.
pub fn is_asset(path: &str) -> bool {
    matches!(
        path,
        "/" | "/index.html" | "/app.js" | "/app.css" | "/favicon.svg"
    )
}

/// The page's file at `path` (a 404 for any other).
pub fn asset(path: &str) -> Response {
    let (content_type, body) = match path {
        "/" | "/index.html" => ("text/html; charset=utf-8", INDEX_HTML),
        "/app.js" => ("text/javascript; charset=utf-8", APP_JS),
        "/app.css" => ("text/css; charset=utf-8", APP_CSS),
        "/favicon.svg" => ("image/svg+xml", FAVICON),
        _ => return Response::error(404, "no such page"),
    };
    Response::bytes(200, content_type, body.as_bytes().to_vec())
        .with_header("Content-Security-Policy", CSP)
        .with_header("Referrer-Policy", "no-referrer")
        .with_header("X-Frame-Options", "DENY")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_page_has_no_inline_script_or_style_and_names_only_its_own_files() {
        assert!(!INDEX_HTML.contains("<script>"));
        assert!(!INDEX_HTML.contains("style="));
        assert!(!INDEX_HTML.contains("<style"));
        let favicon = FAVICON.replace("http://www.w3.org/2000/svg", "");
        for text in [INDEX_HTML, APP_JS, APP_CSS, &favicon] {
            assert!(!text.contains("http://"), "an outside address");
            assert!(!text.contains("https://"), "an outside address");
            assert!(!text.contains("//cdn"), "an outside address");
        }
        for path in ["/", "/app.js", "/app.css"] {
            let r = asset(path);
            assert_eq!(r.status, 200);
            assert!(
                r.headers
                    .iter()
                    .any(|(n, v)| *n == "Content-Security-Policy" && *v == CSP)
            );
        }
        assert_eq!(asset("/other").status, 404);
    }
}
