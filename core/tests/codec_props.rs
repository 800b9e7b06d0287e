//! Property tests: nothing in the vocabulary panics on hostile input, the codec
//! round-trips on bins, and the grammar and the parser agree on arbitrary text.

use aerodpo_core::grammar::{action_gbnf, Grammar, ACTION_GBNF_ROOT};
use aerodpo_core::{Action, ActionBins, Axis, Decision, DirectionHint, FrameHeader, FrameView, Ned, UserTurn};
use proptest::prelude::*;
use std::sync::OnceLock;

fn grammar() -> &'static Grammar {
    static G: OnceLock<Grammar> = OnceLock::new();
    G.get_or_init(|| Grammar::parse(action_gbnf()).unwrap())
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(4000))]

    #[test]
    fn bins_roundtrip(f in 0u8..=98, d in 0u8..=98, y in 0u8..=98, land: bool) {
        let dec = Decision { bins: ActionBins::new(f, d, y).unwrap(), land };
        let text = dec.to_string();
        prop_assert_eq!(Decision::parse(&text).unwrap(), dec);
        let again = Decision::from_action(&dec.action(), land).unwrap();
        prop_assert_eq!(again, dec);
    }

    #[test]
    fn any_float_encodes_without_panic(v in proptest::num::f32::ANY) {
        for axis in Axis::ALL {
            match axis.bin_of(v) {
                Ok(b) => prop_assert!(b <= 98),
                Err(_) => prop_assert!(!v.is_finite()),
            }
            let _ = axis.bin_of_strict(v);
        }
        let _ = Action { forward_m: v, down_m: v, yaw_rad: v }.to_bins();
    }

    #[test]
    fn clipped_values_land_in_the_bin_whose_range_holds_them(v in -10.0f32..10.0) {
        for axis in Axis::ALL {
            let (lo, hi) = axis.range();
            let b = axis.bin_of(v).unwrap();
            let c = v.clamp(lo, hi);
            // `bin_of` nudges by 1e-4 of a bin before truncating (so decoded
            // values encode back to their bin): a value that close below a
            // bin edge belongs to the bin above it. Twice that nudge also
            // covers the f32 round-off of the decoded value.
            let tol = 2e-4 * axis.span() / 98.0;
            let at = axis.value_of(b).unwrap();
            prop_assert!(at <= c + tol, "{axis}: bin {b} starts at {at}, above {c}");
            if b < 98 {
                let next = axis.value_of(b + 1).unwrap();
                prop_assert!(next > c - tol, "{axis}: bin {} starts at {next}, not above {c}", b + 1);
            }
        }
    }

    #[test]
    fn parser_never_panics(s in "\\PC{0,24}") {
        let _ = Decision::parse(&s);
    }

    #[test]
    fn grammar_equals_parser_on_near_misses(s in "[0-9 LANDX9\n]{0,15}") {
        let g = grammar().accepts(ACTION_GBNF_ROOT, &s).unwrap();
        prop_assert_eq!(g, Decision::parse(&s).is_ok(), "disagree on {:?}", s);
    }

    #[test]
    fn grammar_equals_parser_on_mutated_valid_texts(
        f in 0u8..=98, d in 0u8..=98, y in 0u8..=98, land: bool,
        pos in 0usize..13, c in proptest::char::any(), op in 0u8..3,
    ) {
        let mut s: Vec<char> = Decision { bins: ActionBins::new(f, d, y).unwrap(), land }.to_string().chars().collect();
        let p = pos.min(s.len());
        match op {
            0 => s.insert(p, c),
            1 => { if p < s.len() { s.remove(p); } }
            _ => { if p < s.len() { s[p] = c; } }
        }
        let s: String = s.into_iter().collect();
        let g = grammar().accepts(ACTION_GBNF_ROOT, &s).unwrap();
        prop_assert_eq!(g, Decision::parse(&s).is_ok(), "disagree on {:?}", s);
    }

    #[test]
    fn hints_never_panic(d in proptest::num::f64::ANY, n in proptest::num::f32::ANY, e in proptest::num::f32::ANY, yaw in proptest::num::f32::ANY) {
        let _ = DirectionHint::from_bearing_deg(d);
        let _ = DirectionHint::from_bearing_rad(d);
        let _ = DirectionHint::from_offset(Ned::new(n, e, 0.0), yaw);
    }

    #[test]
    fn hint_is_invariant_to_full_turns(d in -180.0f64..180.0, k in -3i32..3) {
        // Away from the boundaries, adding whole turns does not change the hint.
        let near = [-180.0, -120.0, -60.0, -15.0, 15.0, 60.0, 120.0, 180.0].iter().any(|b: &f64| (d - b).abs() < 1e-6);
        prop_assume!(!near);
        prop_assert_eq!(DirectionHint::from_bearing_deg(d).unwrap(), DirectionHint::from_bearing_deg(d + 360.0 * k as f64).unwrap());
    }

    #[test]
    fn prompts_never_panic(s in "\\PC{0,40}") {
        if let Ok(t) = UserTurn::new(DirectionHint::Right, &s) {
            let text = t.with_image_marker("<__media__>");
            if let Ok(text) = text {
                prop_assert!(text.ends_with("\nAction: "));
            }
        }
    }

    #[test]
    fn frame_views_never_panic(
        w in 0u32..70, h in 0u32..200, views in 0u32..6, flags in 0u32..4, len in 0usize..60_000,
    ) {
        let hdr = FrameHeader { seq: 1, stamp_ns: 2, width: w, height: h, views, flags };
        let buf = vec![0u8; len];
        match FrameView::new(&hdr, &buf) {
            Ok(v) => {
                prop_assert_eq!(v.layout().payload_len(), len);
                prop_assert_eq!(v.rgb().len(), (w * h * 3) as usize);
            }
            Err(e) => prop_assert!(!e.to_string().is_empty()),
        }
    }
}
