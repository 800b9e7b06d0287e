//! `aerodpo-bridge`: MAVLink 2 link to PX4 offboard / ArduPilot guided (probe, takeoff, goto, hold, land)
//!
//! Not built yet: this binary says so and exits non-zero rather than pretend.

fn main() -> std::process::ExitCode {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let msg = "aerodpo-bridge: MAVLink 2 link to PX4 offboard / ArduPilot guided (probe, takeoff, goto, hold, land)\n\nNOT BUILT YET — this tool is planned but has no working commands in this version.\nIt does nothing and exits with status 2.";
    if args.iter().any(|a| a == "--help" || a == "-h") {
        println!("{msg}");
    } else {
        eprintln!("{msg}");
    }
    std::process::ExitCode::from(2)
}
