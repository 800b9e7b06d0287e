//! The `aerodpo-sim` binary: determinism across two processes, the JSON shapes,
//! and clear errors (no panics) on bad input.

use std::process::Command;

fn sim(args: &[&str]) -> (i32, String, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_aerodpo-sim")).args(args).output().expect("run aerodpo-sim");
    (
        out.status.code().unwrap_or(-1),
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    )
}

#[test]
fn two_processes_give_identical_observations_and_metrics() {
    for (split, route, policy) in
        [("seen", "2", "expert"), ("unseen-map", "5", "greedy-direction"), ("seen", "3", "reactive")]
    {
        let args = ["trace", "--split", split, "--route", route, "--policy", policy, "--steps", "40", "--json"];
        let (c1, a, e1) = sim(&args);
        let (c2, b, _) = sim(&args);
        assert_eq!((c1, c2), (0, 0), "{e1}");
        assert_eq!(a, b, "same route + actions must give the same bytes");
        let v: serde_json::Value = serde_json::from_str(&a).unwrap();
        assert!(!v["steps"].as_array().unwrap().is_empty());
        assert!(v["steps"][0]["rgb_hash"].is_string());
        assert!(v["result"]["ne_m"].is_number());
    }
}

#[test]
fn fly_prints_the_report_shape() {
    let (code, out, err) = sim(&["fly", "--policy", "expert", "--split", "unseen-object", "--episodes", "4", "--json"]);
    assert_eq!(code, 0, "{err}");
    let v: serde_json::Value = serde_json::from_str(out.trim()).unwrap();
    for k in ["split", "episodes", "ne", "sr", "osr", "spl", "cr", "ncf", "easy", "hard", "ncf_breakdown"] {
        assert!(v.get(k).is_some(), "missing {k} in {out}");
    }
    assert_eq!(v["split"], "unseen-object");
    assert_eq!(v["episodes"], 4);
    for k in ["episodes", "ne", "sr", "osr", "spl", "cr", "ncf"] {
        assert!(v["easy"].get(k).is_some() && v["hard"].get(k).is_some());
    }
}

#[test]
fn render_writes_three_pngs_and_plots_work() {
    let dir = std::env::temp_dir().join(format!("aerodpo-sim-cli-{}", std::process::id()));
    let d = dir.to_str().unwrap();
    let (code, _, err) = sim(&["render", "--split", "seen", "--route", "0", "--size", "32", "--out", d]);
    assert_eq!(code, 0, "{err}");
    for f in ["mosaic.png", "depth.png", "map.png"] {
        let bytes = std::fs::read(dir.join(f)).unwrap();
        assert_eq!(&bytes[1..4], b"PNG", "{f}");
    }
    let img = image::open(dir.join("mosaic.png")).unwrap();
    assert_eq!((img.width(), img.height()), (32, 64));
    let plots = dir.join("plots");
    let p = plots.to_str().unwrap();
    let (code, _, err) =
        sim(&["fly", "--policy", "greedy-direction", "--split", "seen", "--episodes", "2", "--plot", p]);
    assert_eq!(code, 0, "{err}");
    assert!(plots.join("seen_0001.png").exists());
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn bad_input_gets_clear_errors() {
    let cases: &[(&[&str], &str)] = &[
        (&["fly", "--policy", "expert", "--split", "valid", "--episodes", "3"], "valid splits"),
        (&["fly", "--policy", "pilot-x", "--split", "seen", "--episodes", "3"], "pilot-x"),
        (&["fly", "--policy", "expert", "--split", "seen", "--episodes", "0"], "at least 1"),
        (&["render", "--split", "seen", "--route", "300", "--out", "/tmp/x"], "does not exist"),
        (&["render", "--split", "seen", "--route", "0", "--size", "0", "--out", "/tmp/x"], "out of range"),
        (&["render", "--split", "seen", "--route", "0", "--size", "100000", "--out", "/tmp/x"], "out of range"),
        (&["render", "--split", "seen", "--route", "0", "--size", "8", "--out", "/proc/nope/dir"], "output directory"),
        (&["trace", "--split", "seen", "--route", "-1"], "-1"),
        (&["bench", "--seconds=-2"], "out of range"),
        (
            &["fly", "--policy", "reactive", "--split", "seen", "--episodes", "1", "--cruise-altitude=-3"],
            "--cruise-altitude",
        ),
        (
            &["fly", "--policy", "expert", "--split", "seen", "--episodes", "1", "--cruise-altitude", "40"],
            "--cruise-altitude",
        ),
        (
            &["fly", "--policy", "reactive", "--split", "seen", "--episodes", "1", "--lookahead-width", "11"],
            "--lookahead-width",
        ),
        (
            &["fly", "--policy", "greedy-direction", "--split", "seen", "--episodes", "1", "--lookahead-width", "2"],
            "--lookahead-width",
        ),
        (
            &["fly", "--policy", "reactive", "--split", "seen", "--episodes", "1", "--land-radius", "20"],
            "--land-radius",
        ),
        (&["fly", "--policy", "expert", "--split", "seen", "--episodes", "1", "--land-radius", "12"], "--land-radius"),
    ];
    for (args, needle) in cases {
        let (code, _, err) = sim(args);
        assert_ne!(code, 0, "{args:?} should fail");
        assert!(!err.contains("panicked"), "{args:?} panicked: {err}");
        assert!(err.contains(needle), "{args:?}: {err}");
    }
}
