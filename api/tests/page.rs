//! The map page in a real browser: starts the server on a loopback port and runs
//! `api/tests/page/page.test.mjs` (playwright-core driving Debian's headless Chromium) against it.
//! Needs `node`, `/usr/bin/chromium` and `api/web/node_modules` (installed here with `npm ci` from
//! the lock file when missing); `scripts/setup.sh --test` installs the first two.

mod support;

use std::path::PathBuf;
use std::process::Command;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Arc;

use support::*;

fn web_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("web")
}

fn ensure_node_modules() {
    if web_dir()
        .join("node_modules/playwright-core/package.json")
        .is_file()
    {
        return;
    }
    let status = Command::new("npm")
        .args(["ci", "--no-audit", "--no-fund"])
        .current_dir(web_dir())
        .status()
        .expect("npm (Node.js) is needed for the map page test");
    assert!(status.success(), "npm ci in api/web failed");
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_map_page_draws_each_region_and_clicks_show_the_region() {
    assert!(
        std::path::Path::new("/usr/bin/chromium").exists()
            || std::env::var_os("CHROMIUM").is_some(),
        "the map page test needs Chromium: apt-get install -y chromium (scripts/setup.sh --test)"
    );
    ensure_node_modules();
    let dir = tempfile::tempdir().unwrap();
    let server = start(config(
        fixture_map(dir.path()),
        dir.path().join("no-models"),
    ))
    .await;
    let base = format!("http://{}", server.addr);
    let target = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target");
    std::fs::create_dir_all(&target).unwrap();
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/page/page.test.mjs");
    for (city, shot) in [("MIA", "page.png"), ("PIT", "page-PIT.png")] {
        let screenshot = target.join(shot);
        let _ = std::fs::remove_file(&screenshot);
        let out = tokio::process::Command::new("node")
            .arg(&script)
            .arg(&base)
            .arg(city)
            .arg(&screenshot)
            .output()
            .await
            .expect("node runs");
        let stdout = String::from_utf8_lossy(&out.stdout);
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            out.status.success(),
            "page test for {city} failed:\n{stdout}\n{stderr}"
        );
        let summary: serde_json::Value = serde_json::from_str(stdout.trim()).expect("summary JSON");
        assert_eq!(summary["cells"], 2, "{summary}");
        assert_eq!(summary["clicks"].as_array().unwrap().len(), 2);
        assert!(
            std::fs::metadata(&screenshot).unwrap().len() > 5_000,
            "screenshot too small"
        );
    }
    server.shutdown().await.unwrap();
}

/// A tile server on loopback: every `/{z}/{x}/{y}.png` is the same light 256×256 PNG; counts
/// the tiles it served.
async fn tile_server() -> (std::net::SocketAddr, Arc<AtomicUsize>) {
    let mut png = Vec::new();
    image::RgbImage::from_pixel(256, 256, image::Rgb([214, 226, 236]))
        .write_to(&mut std::io::Cursor::new(&mut png), image::ImageFormat::Png)
        .unwrap();
    let served = Arc::new(AtomicUsize::new(0));
    let count = served.clone();
    let app = axum::Router::new().route(
        "/{z}/{x}/{file}",
        axum::routing::get(move || {
            let (png, count) = (png.clone(), count.clone());
            async move {
                count.fetch_add(1, Ordering::Relaxed);
                ([("content-type", "image/png")], png)
            }
        }),
    );
    let listener = tokio::net::TcpListener::bind("127.0.0.1:0").await.unwrap();
    let addr = listener.local_addr().unwrap();
    tokio::spawn(async move { axum::serve(listener, app).await.unwrap() });
    (addr, served)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_configured_tile_layer_is_drawn_under_the_regions_with_its_attribution() {
    ensure_node_modules();
    let (tiles, served) = tile_server().await;
    let dir = tempfile::tempdir().unwrap();
    let mut c = config(fixture_map(dir.path()), dir.path().join("no-models"));
    c.tile_url = Some(format!("http://{tiles}/{{z}}/{{x}}/{{y}}.png"));
    c.tile_attribution = Some("Test tiles, loopback".into());
    let server = start(c).await;
    let screenshot = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/page-tiles.png");
    let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/page/page.test.mjs");
    let out = tokio::process::Command::new("node")
        .arg(&script)
        .arg(format!("http://{}", server.addr))
        .arg("MIA")
        .arg(&screenshot)
        .arg(format!("http://{tiles}"))
        .arg("Test tiles, loopback")
        .output()
        .await
        .expect("node runs");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "page test with tiles failed:\n{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let summary: serde_json::Value = serde_json::from_str(stdout.trim()).expect("summary JSON");
    assert!(summary["tiles"].as_u64().unwrap() > 0, "{summary}");
    assert!(
        served.load(Ordering::Relaxed) > 0,
        "the tile server served nothing"
    );
    assert!(
        summary["traces"]["points"].as_u64().unwrap() > 0,
        "{summary}"
    );
    server.shutdown().await.unwrap();
}
