//! Prints the AeroVLA action codec: the value of every bin on each axis, the
//! direction-hint table and an example prompt. `cargo run -p aerodpo-core --example codec_table`
use aerodpo_core::{Axis, Decision, DirectionHint, UserTurn, BIN_MAX};

fn main() {
    println!("AeroVLA action codec: text `FF DD YY[ LAND]`, 99 bins per axis\n");
    println!("{:>4} {:>10} {:>10} {:>10}", "bin", "forward m", "down m", "yaw rad");
    for b in (0..=BIN_MAX).step_by(7).chain(std::iter::once(BIN_MAX)) {
        let v = |a: Axis| a.value_of(b).map(|v| format!("{v:+.4}")).unwrap_or_default();
        println!("{b:>4} {:>10} {:>10} {:>10}", v(Axis::Forward), v(Axis::Down), v(Axis::Yaw));
    }
    println!("\nfuzzy direction hints (body-frame bearing → text):");
    for deg in [-170.0, -90.0, -40.0, 0.0, 40.0, 90.0, 170.0] {
        let h = DirectionHint::from_bearing_deg(deg).expect("finite bearing");
        println!("  {deg:>7.1}°  {:?}", h.text());
    }
    let turn = UserTurn::new(DirectionHint::ForwardRight, "a red cylindrical water tank on a rooftop")
        .expect("valid description");
    println!("\nuser turn (image first):\n  {:?}", turn.with_image_marker("<__media__>").expect("marker not in text"));
    for t in ["98 49 49", "00 49 49", "40 30 60 LAND", "40 99 60", "40 30"] {
        match Decision::parse(t) {
            Ok(d) => println!("  {t:<14} → {:?} stop={}", d.action(), d.is_stop()),
            Err(e) => println!("  {t:<14} → error: {e}"),
        }
    }
}
