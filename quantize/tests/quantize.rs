//! Quantization of the committed tiny fixture through llama.cpp, and the
//! errors for bad inputs. Nothing here modifies the fixture.

use aerodpo_quantize::modeldir::quantize_model_dir;
use aerodpo_quantize::{quantize_file, QuantType, QuantizeError};
use aerodpo_runtime::gguf::GgufHeader;
use std::path::{Path, PathBuf};
use std::process::Command;

fn fixture() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/aerodpo-tiny-init")
}

fn bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(Result::ok)
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.contains("partial"))
        .collect()
}

#[test]
fn q8_0_text_model_has_q8_0_weights_and_input_is_untouched() {
    let dir = tempfile::tempdir().unwrap();
    let input = fixture().join("model.gguf");
    let before = bytes(&input);
    let out = dir.path().join("m.gguf");
    let r = quantize_file(&input, &out, QuantType::Q8_0, 2).unwrap();
    assert_eq!(bytes(&input), before, "input modified");
    assert_eq!(r.architecture, "qwen3");
    assert!(r.output_bytes < r.input_bytes / 3, "{}", r.summary());
    let h = GgufHeader::read(&out).unwrap();
    assert_eq!(h.file_len, r.output_bytes);
    // Every 2-D weight whose rows divide by 32 is Q8_0 (ggml type 8); norms stay F32.
    for t in &h.tensors {
        if t.dims.len() == 2 && t.name.ends_with(".weight") && t.dims[0] % 32 == 0 {
            assert_eq!(t.ggml_type, 8, "{} is type {}", t.name, t.ggml_type);
        }
        if t.dims.len() == 1 {
            assert_eq!(t.ggml_type, 0, "{} should stay f32", t.name);
        }
    }
    assert!(r.fallbacks.is_empty());
    assert!(leftovers(dir.path()).is_empty());
}

#[test]
fn q4_k_m_reports_the_fallbacks_of_narrow_rows() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("m4.gguf");
    let r = quantize_file(&fixture().join("model.gguf"), &out, QuantType::Q4KM, 2).unwrap();
    // The fixture's rows (64, 160) do not divide by the 256-wide K-quant blocks.
    assert!(!r.fallbacks.is_empty());
    let h = GgufHeader::read(&out).unwrap();
    for f in &r.fallbacks {
        assert!(f.reason.contains("not divisible by 256"), "{f:?}");
        let t = h.tensor(&f.name).unwrap_or_else(|| panic!("{} missing", f.name));
        assert_eq!(aerodpo_quantize::ggml_type_name(t.ggml_type), f.got);
    }
}

#[test]
fn mmproj_quantizes_too() {
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("mm.gguf");
    let r = quantize_file(&fixture().join("mmproj.gguf"), &out, QuantType::Q8_0, 2).unwrap();
    assert_eq!(r.architecture, "clip");
    assert!(r.type_counts.get("q8_0").copied().unwrap_or(0) > 0, "{}", r.summary());
}

#[test]
fn bad_inputs_are_clear_errors_and_leave_nothing_behind() {
    let dir = tempfile::tempdir().unwrap();
    let d = dir.path();
    // Not a GGUF.
    let junk = d.join("junk.gguf");
    std::fs::write(&junk, b"this is not a model").unwrap();
    let e = quantize_file(&junk, &d.join("o.gguf"), QuantType::Q8_0, 1).unwrap_err();
    assert!(matches!(e, QuantizeError::Input(_)), "{e}");
    assert!(e.to_string().contains("junk.gguf"), "{e}");
    // Truncated.
    let full = bytes(&fixture().join("model.gguf"));
    let cut = d.join("cut.gguf");
    std::fs::write(&cut, &full[..full.len() / 2]).unwrap();
    let e = quantize_file(&cut, &d.join("o.gguf"), QuantType::Q8_0, 1).unwrap_err();
    assert!(e.to_string().contains("truncated"), "{e}");
    // Output = input.
    let copy = d.join("copy.gguf");
    std::fs::write(&copy, &full).unwrap();
    let e = quantize_file(&copy, &copy, QuantType::Q8_0, 1).unwrap_err();
    assert!(matches!(e, QuantizeError::SameFile(_)), "{e}");
    assert_eq!(bytes(&copy), full);
    // Missing output directory.
    let e = quantize_file(&copy, &d.join("nope/o.gguf"), QuantType::Q8_0, 1).unwrap_err();
    assert!(e.to_string().contains("does not exist"), "{e}");
    assert!(!d.join("o.gguf").exists());
    assert!(leftovers(d).is_empty(), "{:?}", leftovers(d));
}

#[test]
fn model_dir_gets_one_directory_per_type_and_a_card() {
    let dir = tempfile::tempdir().unwrap();
    let src = dir.path().join("tiny");
    std::fs::create_dir(&src).unwrap();
    for f in ["model.gguf", "mmproj.gguf", "config.toml"] {
        std::fs::copy(fixture().join(f), src.join(f)).unwrap();
    }
    std::fs::write(src.join("README.md"), "# tiny\n\nA model card.\n").unwrap();
    let out = dir.path().join("out");
    let reports = quantize_model_dir(&src, &[QuantType::Q8_0, QuantType::Q4KM], &out, false, 2).unwrap();
    assert_eq!(reports.len(), 2);
    for (r, name) in reports.iter().zip(["tiny-q8_0", "tiny-q4_k_m"]) {
        let d = out.join(name);
        assert!(d.join("model.gguf").is_file());
        assert_eq!(bytes(&d.join("mmproj.gguf")), bytes(&src.join("mmproj.gguf")), "mmproj copied unchanged");
        assert!(d.join("config.toml").is_file());
        let card = std::fs::read_to_string(d.join("README.md")).unwrap();
        // A short Hugging Face card: front matter first, the form, the link back.
        assert!(card.starts_with("---\nlicense: apache-2.0\n"), "{card}");
        assert!(card.contains("base_model_relation: quantized"), "{card}");
        assert!(card.contains(&format!("the {} form of", r.ty)) && card.contains("(../"), "{card}");
        assert!(card.lines().count() < 40, "{card}");
    }
    // Measured figures kept between the evaluation markers survive a rerun;
    // the GGUF comes out byte for byte the same (derived deterministically).
    let d = out.join("tiny-q8_0");
    let before = bytes(&d.join("model.gguf"));
    let card = std::fs::read_to_string(d.join("README.md")).unwrap();
    let block = "<!-- evaluation:begin -->\n| form | SR |\n|---|---|\n| q8_0 | 46 % |\n<!-- evaluation:end -->";
    std::fs::write(d.join("README.md"), format!("{card}\n{block}\n")).unwrap();
    quantize_model_dir(&src, &[QuantType::Q8_0], &out, false, 2).unwrap();
    assert_eq!(bytes(&d.join("model.gguf")), before);
    let again = std::fs::read_to_string(d.join("README.md")).unwrap();
    assert!(again.contains(block) && again.starts_with(&card.trim_end()[..card.trim_end().len().min(200)]), "{again}");
    // The runtime's fast path merges the image and the text in one decoder call
    // only for float matrices (quantized kernels depend on a row's place in a
    // batch): the quantized forms keep two calls, and still decide as plain.
    let one = |d: &Path, mode| {
        let cfg =
            aerodpo_runtime::LlamaConfig { n_threads: Some(1), n_threads_batch: Some(1), mode, ..Default::default() };
        aerodpo_runtime::LlamaPolicy::load(d, &cfg).unwrap()
    };
    assert!(one(&src, aerodpo_runtime::DecodeMode::Fast).merges_text_with_image());
    let q = out.join("tiny-q8_0");
    let (mut fast, mut plain) =
        (one(&q, aerodpo_runtime::DecodeMode::Fast), one(&q, aerodpo_runtime::DecodeMode::Plain));
    assert!(!fast.merges_text_with_image());
    use aerodpo_runtime::Policy;
    for o in aerodpo_runtime::bench::synthetic_observations(3, 8, 96) {
        let turn = aerodpo_core::UserTurn::new(o.hint, o.description).unwrap();
        let ob = aerodpo_runtime::Observation::new(&o.rgb, o.width, o.height, &turn).unwrap();
        assert_eq!(fast.decide(&ob).unwrap().decision, plain.decide(&ob).unwrap().decision);
    }
    let card = std::fs::read_to_string(src.join("README.md")).unwrap();
    assert!(card.starts_with("# tiny"));
    assert!(card.contains("tiny-q8_0") && card.contains("tiny-q4_k_m"), "{card}");
    // Again: rows replaced, not duplicated.
    quantize_model_dir(&src, &[QuantType::Q8_0], &out, false, 2).unwrap();
    let card2 = std::fs::read_to_string(src.join("README.md")).unwrap();
    assert_eq!(card2.matches("tiny-q8_0").count(), 1, "{card2}");
    assert!(leftovers(&out).is_empty());
}

#[test]
fn cli_rejects_unknown_type_and_explains() {
    let out = Command::new(env!("CARGO_BIN_EXE_aerodpo-quantize"))
        .args(["a.gguf", "b.gguf", "--type", "q3_x"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("q3_x") && err.contains("q8_0"), "{err}");
    let out = Command::new(env!("CARGO_BIN_EXE_aerodpo-quantize"))
        .args(["report", "--model", "/nonexistent/model-dir", "--observations", "2"])
        .output()
        .unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("/nonexistent/model-dir"), "{err}");
}

#[test]
fn report_judges_forms_by_their_actions() {
    use aerodpo_quantize::report::{quality_report, ReportConfig};
    use aerodpo_sim::Split;
    let cfg = ReportConfig {
        model: fixture(),
        types: vec![QuantType::Q8_0, QuantType::Q4KM],
        observations: 12,
        observation_split: Split::Seen,
        view_size: 96,
        episodes: 1,
        split: Split::Seen,
        threads: Some(1),
    };
    let r = quality_report(&cfg).unwrap();
    assert_eq!(r.observations, 12);
    let names: Vec<&str> = r.forms.iter().map(|f| f.form.as_str()).collect();
    assert_eq!(names, ["reference", "q8_0", "q4_k_m"]);
    // The reference agrees with itself exactly.
    assert_eq!(r.forms[0].agreement, 1.0);
    assert_eq!(r.forms[0].mean_abs_dbin, [0.0; 3]);
    for f in &r.forms {
        assert!((0.0..=1.0).contains(&f.agreement));
        assert!(f.latency_ms_median > 0.0);
        let cl = f.closed_loop.as_ref().unwrap();
        assert_eq!(cl.episodes, 1);
    }
    assert!(r.forms[1].model_bytes < r.forms[0].model_bytes / 3);
    assert!(r.forms[2].model_bytes < r.forms[1].model_bytes);
    assert!(r.table().contains("| q8_0 |"));
}
