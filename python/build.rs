//! Records the Cargo profile the package was built in (`anyd.BUILD_PROFILE`: `debug` for the dev
//! profile scripts/setup.sh uses, `release`), so a benchmark can say what it measured.

fn main() {
    let profile = std::env::var("PROFILE").unwrap_or_else(|_| "unknown".to_string());
    println!("cargo:rustc-env=ANYD_PY_PROFILE={profile}");
    println!("cargo:rerun-if-changed=build.rs");
}
