//! The `aerodpo-fly` binary end to end on the fixture.

mod common;

use common::fixture_dir;
use std::path::Path;
use std::process::Command;

fn fly() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_aerodpo-fly"));
    c.env("RUST_LOG", "error");
    c
}

fn mosaic_png(dir: &Path) -> std::path::PathBuf {
    let o = &aerodpo_runtime::bench::synthetic_observations(21, 1, 96)[0];
    let p = dir.join("mosaic.png");
    image::RgbImage::from_raw(96, 192, o.rgb.clone()).unwrap().save(&p).unwrap();
    p
}

#[test]
fn once_prints_a_decision_with_stage_timings() {
    let d = tempfile::tempdir().unwrap();
    let png = mosaic_png(d.path());
    let out = fly()
        .args(["once", "--model"])
        .arg(fixture_dir())
        .arg("--image")
        .arg(&png)
        .args(["--object", "a red water tower", "--bearing-deg", "-30", "--threads", "1", "--json"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    let text = v["decision"].as_str().unwrap();
    aerodpo_core::Decision::parse(text).unwrap();
    assert_eq!(v["hint"], "forward-left");
    for k in ["tokenize_ms", "encode_ms", "prefill_ms", "decode_ms", "total_ms"] {
        assert!(v["timings_ms"][k].as_f64().unwrap() >= 0.0, "{k}");
    }
    assert!(v["timings_ms"]["encode_ms"].as_f64().unwrap() > 0.0);
    // The plain path agrees.
    let plain = fly()
        .args(["once", "--model"])
        .arg(fixture_dir())
        .arg("--image")
        .arg(&png)
        .args(["--object", "a red water tower", "--bearing-deg", "-30", "--threads", "1", "--plain", "--json"])
        .output()
        .unwrap();
    let p: serde_json::Value = serde_json::from_slice(&plain.stdout).unwrap();
    assert_eq!(p["decision"], v["decision"]);
    // A missing image is an error naming it (status 1).
    let bad = fly()
        .args(["once", "--model"])
        .arg(fixture_dir())
        .args(["--image", "/nonexistent/m.png", "--object", "x", "--bearing-deg", "0"])
        .output()
        .unwrap();
    assert_eq!(bad.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("/nonexistent/m.png"));
    // A context too small for the prompt (144 image tokens + text) is an error saying so;
    // one below llama.cpp's minimum is refused before loading.
    for (ctx, says) in [("100", "context holds 100"), ("32", "n_ctx 32")] {
        let small = fly()
            .args(["once", "--model"])
            .arg(fixture_dir())
            .arg("--image")
            .arg(&png)
            .args(["--object", "x", "--bearing-deg", "0", "--threads", "1", "--context", ctx])
            .output()
            .unwrap();
        let err = String::from_utf8_lossy(&small.stderr);
        assert_eq!(small.status.code(), Some(1), "{err}");
        assert!(err.contains(says), "--context {ctx}: {err}");
    }
}

#[test]
fn run_validates_everything_then_needs_a_flight_controller() {
    let d = tempfile::tempdir().unwrap();
    let example =
        std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../configs/fly.example.toml")).unwrap();
    let n = std::time::SystemTime::now().duration_since(std::time::UNIX_EPOCH).unwrap().as_nanos();
    let cfg = example
        .replace("dir = \"../fixtures/aerodpo-tiny-init\"", &format!("dir = {:?}", fixture_dir().display().to_string()))
        .replace(
            "service = \"aerodpo/camera/mosaic\"",
            &format!("service = \"aerodpo/test/cli/{}/{n}\"", std::process::id()),
        )
        .replace("udpin:0.0.0.0:14540", &format!("udpin:127.0.0.1:{}", free_udp_port()));
    let path = d.path().join("fly.toml");
    std::fs::write(&path, &cfg).unwrap();
    let out = fly().args(["run", "--json", "--config"]).arg(&path).output().unwrap();
    // Everything is valid; nobody answers on the link: status 1, naming the link.
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(String::from_utf8_lossy(&out.stderr).contains("connecting to the flight controller"));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["mavlink"]["autopilot"], "px4");
    assert_eq!(v["summary"]["architecture"], "qwen3");
    // A bad value: status 1 and the key named.
    std::fs::write(&path, cfg.replace("max_steps = 200", "max_steps = 999")).unwrap();
    let out = fly().args(["run", "--config"]).arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("limits.max_steps"));
    // A model directory that does not exist.
    std::fs::write(&path, cfg.replace(&fixture_dir().display().to_string(), "/nonexistent/model")).unwrap();
    let out = fly().args(["run", "--config"]).arg(&path).output().unwrap();
    assert_eq!(out.status.code(), Some(1));
    assert!(String::from_utf8_lossy(&out.stderr).contains("/nonexistent/model"));
}

#[test]
fn bench_reports_both_paths_and_the_bare_loop() {
    let out = fly()
        .args(["bench", "--model"])
        .arg(fixture_dir())
        .args(["--n", "4", "--warmup", "1", "--threads", "1", "--threads-batch", "1", "--json"])
        .args(["--flash-attn", "on", "--cache-type-k", "f32"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    assert_eq!(v["observations"], 4);
    assert_eq!((&v["flash_attn"], &v["kv_cache"]), (&serde_json::json!("on"), &serde_json::json!(["f32", "f16"])));
    assert_eq!(v["merged_image_text"], true, "the fixture's decoder takes plain positions");
    assert_eq!(v["agreement"], 1.0);
    for k in ["ratio_plain", "ratio_fast"] {
        let r = v[k].as_f64().unwrap();
        assert!(r > 0.0, "{k}");
        let ci = &v[format!("{k}_ci95")];
        let (lo, hi) = (ci[0].as_f64().unwrap(), ci[1].as_f64().unwrap());
        // (A percentile interval of 4 observations need not hold the point estimate.)
        assert!(lo > 0.0 && lo <= hi && hi.is_finite(), "{k} interval [{lo}, {hi}]");
    }
    let (drafted, kept) =
        (v["mean_drafted_tokens"].as_f64().unwrap(), v["mean_accepted_draft_tokens"].as_f64().unwrap());
    assert!(kept >= 0.0 && kept <= drafted, "drafts: {kept} kept of {drafted}");
    for path in ["plain", "fast"] {
        for s in ["tokenize_ms", "encode_ms", "prefill_ms", "decode_ms", "total_ms"] {
            assert!(v[path][s]["median"].as_f64().unwrap() <= v[path][s]["p90"].as_f64().unwrap(), "{path}.{s}");
        }
    }
}

fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port()
}

/// Every shipped model directory declares the mosaic it was trained on, so a
/// frame of another size is refused by name (here a 192 × 192 square for a
/// model trained on 96 × 192 mosaics).
#[test]
fn the_shipped_model_refuses_a_frame_of_another_size() {
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("..");
    for dir in ["aerodpo-tiny-sft", "aerodpo-tiny-sft-q8_0", "aerodpo-tiny-sft-q4_k_m", "aerodpo-tiny-sft-cruise40"] {
        let files = aerodpo_runtime::ModelFiles::discover(&root.join("models").join(dir), &Default::default()).unwrap();
        assert_eq!(files.card.and_then(|c| c.mosaic), Some([96, 192]), "{dir}/model.toml");
    }
    let d = tempfile::tempdir().unwrap();
    let square = d.path().join("square.png");
    image::RgbImage::from_pixel(192, 192, image::Rgb([90, 120, 200])).save(&square).unwrap();
    let out = fly()
        .args(["once", "--model"])
        .arg(root.join("models/aerodpo-tiny-sft"))
        .arg("--image")
        .arg(&square)
        .args(["--object", "a red water tower", "--bearing-deg", "0", "--threads", "1"])
        .output()
        .unwrap();
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("192×192") && err.contains("96×192"), "{err}");
}
