//! End-to-end tests: the real `anyd` binary on the embedded default data (`data/`).

use std::process::Command;

fn anyd() -> Command {
    Command::new(env!("CARGO_BIN_EXE_anyd"))
}

#[test]
fn help_lists_every_command() {
    let out = anyd().arg("--help").output().expect("run anyd --help");
    assert!(out.status.success());
    let text = String::from_utf8_lossy(&out.stdout);
    for cmd in ["regions", "pseudolabel", "serve", "demo"] {
        assert!(text.contains(cmd), "`anyd --help` does not mention {cmd}:\n{text}");
    }
}
