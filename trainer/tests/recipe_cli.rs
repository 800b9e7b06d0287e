//! `aerodpo-train <command> --recipe FILE`: the shipped recipe parses into its
//! stages as typed command lines, flags override its keys, and mistakes name
//! the stage.

use std::process::Command;

fn train(args: &[&str]) -> (bool, String) {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    let out = Command::new(env!("CARGO_BIN_EXE_aerodpo-train")).current_dir(&root).args(args).output().unwrap();
    (out.status.success(), String::from_utf8_lossy(&out.stderr).into_owned())
}

#[test]
fn the_shipped_recipe_parses_into_its_stages_and_flags_override_keys() {
    let (ok, err) = train(&["sft", "--recipe", "recipes/sft-gc.toml", "--dry-run", "--steps", "7"]);
    assert!(ok, "{err}");
    let stages: Vec<&str> = err.lines().filter(|l| l.contains(" stage ")).collect();
    assert_eq!(stages.len(), 5, "{err}");
    assert!(stages[0].contains("stage scene-600: demos ") && !stages[0].contains("--steps 7"), "{err}");
    for (line, name) in stages[2..].iter().zip(["sfa", "gb", "gc"]) {
        assert!(line.contains(&format!("stage {name}: sft ")) && line.ends_with("--steps 7"), "{line}");
    }
    assert!(
        stages[4].contains("--init runs/gb/ckpt") && stages[4].contains("--stop-hints straight-ahead,forward-left")
    );
    let (ok, err) = train(&["sft", "--recipe", "recipes/sft-gc.toml", "--dry-run", "--stage", "gc"]);
    assert!(ok && err.lines().filter(|l| l.contains(" stage ")).count() == 1, "{err}");
}

#[test]
fn recipe_mistakes_are_named() {
    let (ok, err) = train(&["sft", "--recipe", "recipes/sft-gc.toml", "--dry-run", "--stage", "nope"]);
    assert!(!ok && err.contains("no stage \"nope\"") && err.contains("gc"), "{err}");
    let (ok, err) = train(&["sft", "--recipe", "recipes/sft-gc.toml", "--dry-run", "--stepz", "3"]);
    assert!(!ok && err.contains("stage sfa") && err.contains("--stepz"), "{err}");
    let (ok, err) = train(&["sft", "--recipe", "/nonexistent/r.toml"]);
    assert!(!ok && err.contains("/nonexistent/r.toml"), "{err}");
}
