//! The `aerodpo-train` binary end to end: init → export from a clean directory,
//! reproducible bytes, clear errors, and the planned subcommands saying so.

mod common;

use std::process::Command;

fn train() -> Command {
    Command::new(env!("CARGO_BIN_EXE_aerodpo-train"))
}

#[test]
fn init_then_export_reproduces_the_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let init_dir = dir.path().join("init");
    let out = train()
        .args(["init", "--config"])
        .arg(common::repo().join("configs/fixture.toml"))
        .args(["--seed", "0", "--checkpoint", "--json", "--out"])
        .arg(&init_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["total_params"], 314_944);
    let export_dir = dir.path().join("export");
    let out = train().args(["export", "--checkpoint"]).arg(&init_dir).arg("--out").arg(&export_dir).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    for f in ["model.gguf", "mmproj.gguf", "config.toml"] {
        let a = std::fs::read(common::fixture_dir().join(f)).unwrap();
        assert!(a == std::fs::read(init_dir.join(f)).unwrap(), "init {f}");
        assert!(a == std::fs::read(export_dir.join(f)).unwrap(), "export {f}");
    }
}

#[test]
fn bad_inputs_are_errors_not_panics() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("bad.toml");
    std::fs::write(&bad, "name = \"x\"\n[text]\nhidden_size = 0\n").unwrap();
    let out = train().args(["init", "--config"]).arg(&bad).arg("--out").arg(dir.path().join("o")).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("bad.toml") && !err.contains("panicked"), "{err}");
    let out = train()
        .args(["export", "--checkpoint"])
        .arg(dir.path())
        .arg("--out")
        .arg(dir.path().join("o"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("config.toml") && !err.contains("panicked"), "{err}");
    let out = train().args(["init", "--config", "x.toml", "--out", "o", "--dtype", "q3"]).output().unwrap();
    assert_eq!(out.status.code(), Some(2)); // clap usage error
}

#[test]
fn every_subcommand_is_listed_and_needs_its_arguments() {
    for sub in ["demos", "sft", "eval"] {
        let out = train().arg(sub).output().unwrap();
        assert_eq!(out.status.code(), Some(2), "{sub}"); // clap: required arguments missing
        assert!(String::from_utf8_lossy(&out.stderr).contains("--"), "{sub}");
    }
    let out = train().arg("--help").output().unwrap();
    assert!(out.status.success());
    let help = String::from_utf8_lossy(&out.stdout);
    for sub in ["init", "export", "parity", "bench", "demos", "sft", "eval"] {
        assert!(help.contains(sub), "{help}");
    }
}
