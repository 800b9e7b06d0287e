//! The `aerodpo-train` binary end to end: init → export from a clean directory,
//! reproducible bytes, clear errors, and the planned subcommands saying so.

mod common;

use std::process::Command;

fn train() -> Command {
    Command::new(env!("CARGO_BIN_EXE_aerodpo-train"))
}

/// `init --config configs/fixture.toml --seed SEED --checkpoint --out OUT`, plus `extra`.
fn init_fixture(seed: &str, out: &std::path::Path, extra: &[&str]) -> std::process::Output {
    train()
        .args(["init", "--config"])
        .arg(common::repo().join("configs/fixture.toml"))
        .args(["--seed", seed, "--checkpoint"])
        .args(extra)
        .arg("--out")
        .arg(out)
        .output()
        .unwrap()
}

#[test]
fn init_then_export_reproduces_the_fixture() {
    let dir = tempfile::tempdir().unwrap();
    let init_dir = dir.path().join("init");
    let out = init_fixture("0", &init_dir, &["--json"]);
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
    for sub in ["init", "export", "average", "parity", "bench", "demos", "sft", "eval"] {
        assert!(help.contains(sub), "{help}");
    }
}

#[test]
fn average_writes_a_checkpoint_its_export_and_a_record_and_refuses_bad_weights() {
    let dir = tempfile::tempdir().unwrap();
    let init = |seed: &str| {
        let d = dir.path().join(format!("seed{seed}"));
        let out = init_fixture(seed, &d, &[]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        d
    };
    let (a, b) = (init("0"), init("1"));
    let avg = dir.path().join("avg");
    let out = train()
        .args(["average", "--checkpoint"])
        .arg(&a)
        .arg(&b)
        .args(["--weights", "1,3", "--dtype", "f32", "--json", "--out"])
        .arg(&avg)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(summary["total_params"], 314_944);
    let record: serde_json::Value = serde_json::from_slice(&std::fs::read(avg.join("average.json")).unwrap()).unwrap();
    assert_eq!(record["weights"], serde_json::json!([0.25, 0.75]));
    assert_eq!(record["checkpoints"].as_array().unwrap().len(), 2);
    for f in ["model.safetensors", "config.toml", "model/model.gguf", "model/mmproj.gguf", "model/config.toml"] {
        assert!(avg.join(f).is_file(), "{f}");
    }
    // The mean is neither input.
    let gguf = std::fs::read(avg.join("model/model.gguf")).unwrap();
    assert!(
        gguf != std::fs::read(a.join("model.gguf")).unwrap() && gguf != std::fs::read(b.join("model.gguf")).unwrap()
    );
    // The average is a checkpoint: exporting it gives the same bytes.
    let re = dir.path().join("re");
    let out = train().args(["export", "--checkpoint"]).arg(&avg).arg("--out").arg(&re).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(std::fs::read(re.join("model.gguf")).unwrap() == gguf);

    let out = train()
        .args(["average", "--checkpoint"])
        .arg(&a)
        .arg(&b)
        .args(["--weights", "1,-1", "--out"])
        .arg(dir.path().join("bad"))
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("weights") && !err.contains("panicked"), "{err}");
    assert!(!dir.path().join("bad").exists(), "a refused average wrote its output directory");
}
