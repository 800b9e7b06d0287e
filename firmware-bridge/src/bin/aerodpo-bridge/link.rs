//! The link flags every subcommand shares: where the autopilot is, which flavour, the
//! origin and the rates; and the connected bridge they make.

use aerodpo_bridge::{AutopilotChoice, Bridge, BridgeConfig, GeoPoint, LinkAddress};
use anyhow::{Context, Result};
use clap::{Args, ValueEnum};
use std::path::PathBuf;

#[derive(Clone, Copy, ValueEnum)]
pub(crate) enum Flavour {
    /// Detect from the heartbeat.
    Auto,
    /// PX4 (OFFBOARD).
    Px4,
    /// ArduPilot Copter (GUIDED).
    Ardupilot,
}

#[derive(Args)]
pub(crate) struct LinkArgs {
    /// Flight-controller address (see --help).
    pub(crate) addr: String,
    /// TOML configuration (limits, stream rate, timeouts, EKF origin, ...); flags override it.
    #[arg(long)]
    pub(crate) config: Option<PathBuf>,
    /// Which autopilot to expect.
    #[arg(long, value_enum, default_value_t = Flavour::Auto)]
    pub(crate) flavour: Flavour,
    /// MAVLink 2 signing key file (32 raw bytes or 64 hex digits); unsigned frames are then rejected.
    #[arg(long)]
    pub(crate) signing_key: Option<PathBuf>,
    /// Signing link id.
    #[arg(long, default_value_t = 0)]
    pub(crate) link_id: u8,
    /// Our system id.
    #[arg(long)]
    pub(crate) sysid: Option<u8>,
    /// Our component id (191 = onboard computer).
    #[arg(long)]
    pub(crate) compid: Option<u8>,
    /// Seconds to wait for the first flight-controller heartbeat.
    #[arg(long)]
    pub(crate) connect_timeout: Option<f64>,
    /// EKF origin for ArduPilot without GPS: LAT,LON,ALT (degrees, degrees, m AMSL).
    #[arg(long, value_parser = parse_origin, allow_hyphen_values = true)]
    pub(crate) origin: Option<GeoPoint>,
}

fn parse_origin(s: &str) -> Result<GeoPoint, String> {
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>().map_err(|_| format!("`{x}` is not a number")))
        .collect::<Result<_, _>>()?;
    match v.as_slice() {
        [lat, lon, alt] => Ok(GeoPoint { lat_deg: *lat, lon_deg: *lon, alt_m: *alt }),
        _ => Err(format!("expected LAT,LON,ALT, got {} values", v.len())),
    }
}

impl LinkArgs {
    pub(crate) fn config(&self) -> Result<BridgeConfig> {
        let addr: LinkAddress = self.addr.parse()?;
        let mut c = match &self.config {
            Some(p) => {
                let mut c = BridgeConfig::from_toml_file(p)?;
                c.address = addr;
                c
            }
            None => BridgeConfig::new(addr),
        };
        c.autopilot = match self.flavour {
            Flavour::Auto => c.autopilot,
            Flavour::Px4 => AutopilotChoice::Px4,
            Flavour::Ardupilot => AutopilotChoice::ArduPilot,
        };
        if let Some(k) = &self.signing_key {
            c.signing_key_file = Some(k.clone());
            c.signing_link_id = self.link_id;
        }
        if let Some(s) = self.sysid {
            c.system_id = s;
        }
        if let Some(s) = self.compid {
            c.component_id = s;
        }
        if let Some(t) = self.connect_timeout {
            c.connect_timeout_s = t;
        }
        if self.origin.is_some() {
            c.ekf_origin = self.origin;
        }
        c.validate()?;
        Ok(c)
    }

    pub(crate) fn connect(&self) -> Result<Bridge> {
        let c = self.config()?;
        let addr = c.address.to_string();
        Bridge::connect(c).with_context(|| format!("connecting to {addr}"))
    }
}
