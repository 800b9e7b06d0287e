//! Link and bridge configuration: addresses, signing keys, timeouts, limits (TOML + builder).

use crate::flavour::Autopilot;
use crate::limits::{Limits, LimitsError};
use serde::{Deserialize, Serialize};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Duration;

/// Where the flight controller is, in the `mavlink` crate's address syntax.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum LinkAddress {
    /// `udpin:HOST:PORT` — bind and answer whoever sends to us (e.g. SITL's `udpout`).
    UdpIn(String),
    /// `udpout:HOST:PORT` — send to a flight controller listening there.
    UdpOut(String),
    /// `tcpin:HOST:PORT` — listen and accept one connection.
    TcpIn(String),
    /// `tcpout:HOST:PORT` — connect to a flight controller (e.g. SITL's TCP port 5760).
    TcpOut(String),
    /// `serial:PORT:BAUD` — a UART (telemetry port of the flight controller).
    Serial {
        /// Device path, e.g. `/dev/ttyTHS1`.
        port: String,
        /// Baud rate, e.g. 921600.
        baud: u32,
    },
}

/// Why an address string was refused.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AddressError {
    /// No `scheme:` prefix, or an unknown one.
    #[error("address `{0}`: expected udpin:HOST:PORT, udpout:HOST:PORT, tcpin:HOST:PORT, tcpout:HOST:PORT or serial:PORT:BAUD")]
    Scheme(String),
    /// The `HOST:PORT` part does not end in a valid port number.
    #[error("address `{0}`: `HOST:PORT` needs a port number 0..=65535 after the last `:`")]
    Port(String),
    /// The serial baud rate is missing or not a positive number.
    #[error("address `{0}`: serial needs `serial:PORT:BAUD` with a positive baud rate")]
    Baud(String),
}

impl FromStr for LinkAddress {
    type Err = AddressError;
    fn from_str(s: &str) -> Result<Self, AddressError> {
        let (scheme, rest) = s.split_once(':').ok_or_else(|| AddressError::Scheme(s.into()))?;
        let host_port = |rest: &str| -> Result<String, AddressError> {
            let (host, port) = rest.rsplit_once(':').ok_or_else(|| AddressError::Port(s.into()))?;
            if host.is_empty() || port.parse::<u16>().is_err() {
                return Err(AddressError::Port(s.into()));
            }
            Ok(rest.to_string())
        };
        match scheme {
            "udpin" => Ok(LinkAddress::UdpIn(host_port(rest)?)),
            "udpout" => Ok(LinkAddress::UdpOut(host_port(rest)?)),
            "tcpin" => Ok(LinkAddress::TcpIn(host_port(rest)?)),
            "tcpout" => Ok(LinkAddress::TcpOut(host_port(rest)?)),
            "serial" => {
                let (port, baud) = rest.rsplit_once(':').ok_or_else(|| AddressError::Baud(s.into()))?;
                let baud: u32 = baud.parse().map_err(|_| AddressError::Baud(s.into()))?;
                if port.is_empty() || baud == 0 {
                    return Err(AddressError::Baud(s.into()));
                }
                Ok(LinkAddress::Serial { port: port.into(), baud })
            }
            _ => Err(AddressError::Scheme(s.into())),
        }
    }
}

impl fmt::Display for LinkAddress {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            LinkAddress::UdpIn(a) => write!(f, "udpin:{a}"),
            LinkAddress::UdpOut(a) => write!(f, "udpout:{a}"),
            LinkAddress::TcpIn(a) => write!(f, "tcpin:{a}"),
            LinkAddress::TcpOut(a) => write!(f, "tcpout:{a}"),
            LinkAddress::Serial { port, baud } => write!(f, "serial:{port}:{baud}"),
        }
    }
}

impl TryFrom<String> for LinkAddress {
    type Error = AddressError;
    fn try_from(s: String) -> Result<Self, AddressError> {
        s.parse()
    }
}

impl From<LinkAddress> for String {
    fn from(a: LinkAddress) -> String {
        a.to_string()
    }
}

/// MAVLink 2 signing: a 32-byte secret key and our link id.
#[derive(Clone, PartialEq, Eq)]
pub struct Signing {
    /// The shared secret.
    pub key: [u8; 32],
    /// Our link id (0–255), part of every signature.
    pub link_id: u8,
}

impl fmt::Debug for Signing {
    // Never print the secret.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("Signing").field("key", &"<32 bytes>").field("link_id", &self.link_id).finish()
    }
}

/// Why a signing key file could not be used.
#[derive(Debug, thiserror::Error)]
pub enum SigningKeyError {
    /// The file could not be read.
    #[error("signing key file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The contents are neither 32 raw bytes nor 64 hexadecimal digits.
    #[error("signing key file {path}: expected 32 raw bytes or 64 hex digits, found {found}")]
    Format {
        /// The file.
        path: PathBuf,
        /// What was found instead.
        found: String,
    },
}

impl Signing {
    /// Reads a key file holding either exactly 32 raw bytes or 64 hex digits (whitespace allowed).
    pub fn from_key_file(path: &Path, link_id: u8) -> Result<Self, SigningKeyError> {
        let bytes = std::fs::read(path).map_err(|source| SigningKeyError::Read { path: path.into(), source })?;
        Self::from_key_bytes(&bytes, link_id).map_err(|found| SigningKeyError::Format { path: path.into(), found })
    }

    /// Parses key material (32 raw bytes, or 64 hex digits); the error describes what was found.
    pub fn from_key_bytes(bytes: &[u8], link_id: u8) -> Result<Self, String> {
        let text: Vec<u8> = bytes.iter().copied().filter(|b| !b.is_ascii_whitespace()).collect();
        if text.len() == 64 && text.iter().all(|b| b.is_ascii_hexdigit()) {
            let mut key = [0u8; 32];
            for (i, k) in key.iter_mut().enumerate() {
                let hi = (text[2 * i] as char).to_digit(16).unwrap_or(0);
                let lo = (text[2 * i + 1] as char).to_digit(16).unwrap_or(0);
                *k = (hi * 16 + lo) as u8;
            }
            return Ok(Signing { key, link_id });
        }
        if bytes.len() == 32 {
            let mut key = [0u8; 32];
            key.copy_from_slice(bytes);
            return Ok(Signing { key, link_id });
        }
        Err(format!("{} bytes ({} non-whitespace)", bytes.len(), text.len()))
    }
}

/// Which autopilot to expect.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum AutopilotChoice {
    /// Detect from the flight controller's HEARTBEAT.
    #[default]
    Auto,
    /// Require PX4.
    Px4,
    /// Require ArduPilot Copter.
    ArduPilot,
}

impl AutopilotChoice {
    /// The required flavour, if one is required.
    pub fn required(self) -> Option<Autopilot> {
        match self {
            AutopilotChoice::Auto => None,
            AutopilotChoice::Px4 => Some(Autopilot::Px4),
            AutopilotChoice::ArduPilot => Some(Autopilot::ArduPilot),
        }
    }
}

/// Which clock drives the bridge's timers.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum ClockChoice {
    /// The monotonic wall clock.
    #[default]
    Wall,
    /// The flight controller's `time_boot_ms` (HIL with simulated, possibly accelerated time).
    FlightController,
}

/// How [`crate::Bridge::hold`] holds when no setpoint stream is flying the vehicle (with
/// one, the stream holds the current position in OFFBOARD / GUIDED). Neither choice depends
/// on the pilot's sticks: ArduPilot's LOITER, whose climb rate follows the throttle stick,
/// is never used (with no RC, or the stick low, it sinks into the ground).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum HoldChoice {
    /// A position target at the current position in the external-control mode: ArduPilot
    /// GUIDED (entered if needed; ArduCopter keeps a position target with no timeout, unlike
    /// a velocity target's `GUID_TIMEOUT`). PX4 holds a position target only while a stream
    /// runs (`COM_OF_LOSS_T`), so without one PX4 uses AUTO.LOITER, as for `autopilot`.
    #[default]
    Position,
    /// The autopilot's own stick-free hold mode: ArduPilot BRAKE, PX4 AUTO.LOITER.
    Autopilot,
}

/// A geodetic point (EKF origin for ArduPilot without GPS).
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct GeoPoint {
    /// Latitude, degrees.
    pub lat_deg: f64,
    /// Longitude, degrees.
    pub lon_deg: f64,
    /// Altitude above mean sea level, m.
    pub alt_m: f64,
}

/// The setpoint stream.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct StreamConfig {
    /// Setpoints per second (on the bridge clock): more than 2, at most 50.
    pub rate_hz: f64,
    /// A target older than this (for a primitive: this long after its motion ended) is
    /// replaced by a hold at the current position, s.
    pub decision_timeout_s: f64,
    /// Run the stream thread under `SCHED_FIFO` with this priority (1–99; Linux, needs
    /// `CAP_SYS_NICE` or an rtprio limit). `None` keeps the normal scheduler. If the OS refuses,
    /// the stream runs normally and [`crate::StreamStats::realtime`] says so.
    pub realtime_priority: Option<u8>,
}

impl Default for StreamConfig {
    fn default() -> Self {
        StreamConfig { rate_hz: 20.0, decision_timeout_s: 2.0, realtime_priority: None }
    }
}

impl StreamConfig {
    /// Time between setpoints.
    pub fn period(&self) -> Duration {
        Duration::from_secs_f64(1.0 / self.rate_hz)
    }
    /// The decision timeout.
    pub fn decision_timeout(&self) -> Duration {
        Duration::from_secs_f64(self.decision_timeout_s)
    }
}

/// Everything the bridge needs to know (a TOML file, or built in code).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct BridgeConfig {
    /// Link to the flight controller.
    pub address: LinkAddress,
    /// Our MAVLink system id (usually the vehicle's own, the companion shares it).
    #[serde(default = "d_sysid")]
    pub system_id: u8,
    /// Our component id (191 = MAV_COMP_ID_ONBOARD_COMPUTER).
    #[serde(default = "d_compid")]
    pub component_id: u8,
    /// The flight controller's system id; `None` = the first autopilot heard.
    #[serde(default)]
    pub target_system: Option<u8>,
    /// The flight controller's component id; `None` = the first autopilot heard.
    #[serde(default)]
    pub target_component: Option<u8>,
    /// Which autopilot to expect.
    #[serde(default)]
    pub autopilot: AutopilotChoice,
    /// Which clock drives timers.
    #[serde(default)]
    pub clock: ClockChoice,
    /// Path of a 32-byte signing key; when set, outgoing frames are signed and unsigned
    /// incoming frames are rejected.
    #[serde(default)]
    pub signing_key_file: Option<PathBuf>,
    /// Our signing link id.
    #[serde(default)]
    pub signing_link_id: u8,
    /// Our HEARTBEAT rate, Hz.
    #[serde(default = "d_hb_rate")]
    pub heartbeat_rate_hz: f64,
    /// The flight controller's nominal HEARTBEAT period (1 s for PX4 and ArduPilot), s.
    #[serde(default = "d_fc_period")]
    pub fc_heartbeat_period_s: f64,
    /// The flight controller counts as lost when its HEARTBEAT is overdue by more than this
    /// (no heartbeat for `fc_heartbeat_period_s + fc_heartbeat_timeout_s`, bridge clock), s.
    /// Measuring from the due time, not the last arrival, keeps a 1 Hz heartbeat with
    /// ordinary jitter from tripping a 1 s timeout.
    #[serde(default = "d_fc_timeout")]
    pub fc_heartbeat_timeout_s: f64,
    /// Also lost after this much *wall* time without any frame: a frozen simulated clock
    /// cannot hide a dead link. `None` disables it (lockstep harnesses that pause), s.
    #[serde(default = "d_silence")]
    pub link_silence_timeout_s: Option<f64>,
    /// How long to wait for the first flight-controller HEARTBEAT, s (bridge clock).
    #[serde(default = "d_connect")]
    pub connect_timeout_s: f64,
    /// How long to wait for one COMMAND_ACK, s.
    #[serde(default = "d_cmd_timeout")]
    pub command_timeout_s: f64,
    /// Extra attempts after the first for a command that got no ACK or a temporary rejection.
    #[serde(default = "d_retries")]
    pub command_retries: u32,
    /// How long to wait for the HEARTBEAT to show a commanded mode or arming state, s.
    #[serde(default = "d_confirm")]
    pub confirm_timeout_s: f64,
    /// EKF origin to set on ArduPilot without GPS before GUIDED.
    #[serde(default)]
    pub ekf_origin: Option<GeoPoint>,
    /// Take-off altitude above home (the autopilot's own reference for a take-off: ArduCopter's
    /// `MAV_CMD_NAV_TAKEOFF` altitude is relative to home), m. Where the autopilot reports no
    /// HOME_POSITION, above the local (EKF) origin.
    #[serde(default = "d_takeoff")]
    pub takeoff_altitude_m: f32,
    /// How `hold` holds without a running stream.
    #[serde(default)]
    pub hold: HoldChoice,
    /// Limits that clamp every setpoint.
    #[serde(default)]
    pub limits: Limits,
    /// The setpoint stream.
    #[serde(default)]
    pub stream: StreamConfig,
}

fn d_sysid() -> u8 {
    1
}
fn d_compid() -> u8 {
    191
}
fn d_hb_rate() -> f64 {
    1.0
}
fn d_fc_period() -> f64 {
    1.0
}
fn d_fc_timeout() -> f64 {
    1.0
}
fn d_silence() -> Option<f64> {
    Some(3.0)
}
fn d_connect() -> f64 {
    5.0
}
fn d_cmd_timeout() -> f64 {
    1.0
}
fn d_retries() -> u32 {
    3
}
fn d_confirm() -> f64 {
    3.0
}
fn d_takeoff() -> f32 {
    5.0
}

/// Why a configuration cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The TOML file could not be read.
    #[error("config file {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The TOML file does not parse into a [`BridgeConfig`].
    #[error("config file {path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// What the parser said.
        message: String,
    },
    /// A field is out of range.
    #[error("config field `{field}` = {value}: {why}")]
    Field {
        /// The field.
        field: &'static str,
        /// Its value, as text.
        value: String,
        /// What it must be.
        why: &'static str,
    },
    /// The limits are invalid.
    #[error(transparent)]
    Limits(#[from] LimitsError),
}

impl BridgeConfig {
    /// Defaults for `address`.
    pub fn new(address: LinkAddress) -> Self {
        BridgeConfig {
            address,
            system_id: d_sysid(),
            component_id: d_compid(),
            target_system: None,
            target_component: None,
            autopilot: AutopilotChoice::Auto,
            clock: ClockChoice::Wall,
            signing_key_file: None,
            signing_link_id: 0,
            heartbeat_rate_hz: d_hb_rate(),
            fc_heartbeat_period_s: d_fc_period(),
            fc_heartbeat_timeout_s: d_fc_timeout(),
            link_silence_timeout_s: d_silence(),
            connect_timeout_s: d_connect(),
            command_timeout_s: d_cmd_timeout(),
            command_retries: d_retries(),
            confirm_timeout_s: d_confirm(),
            ekf_origin: None,
            takeoff_altitude_m: d_takeoff(),
            hold: HoldChoice::default(),
            limits: Limits::default(),
            stream: StreamConfig::default(),
        }
    }

    /// Reads and validates a TOML file.
    pub fn from_toml_file(path: &Path) -> Result<Self, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
        Self::from_toml_str(&text, path)
    }

    /// Parses and validates TOML text (`path` names it in errors).
    pub fn from_toml_str(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let cfg: BridgeConfig =
            toml::from_str(text).map_err(|e| ConfigError::Parse { path: path.into(), message: e.to_string() })?;
        cfg.validate()?;
        Ok(cfg)
    }

    /// Checks every range; [`crate::Bridge::connect`] calls it.
    pub fn validate(&self) -> Result<(), ConfigError> {
        fn pos(field: &'static str, v: f64) -> Result<(), ConfigError> {
            if v.is_finite() && v > 0.0 && v < 1e6 {
                Ok(())
            } else {
                Err(ConfigError::Field { field, value: v.to_string(), why: "must be a finite positive number" })
            }
        }
        pos("heartbeat_rate_hz", self.heartbeat_rate_hz)?;
        pos("fc_heartbeat_period_s", self.fc_heartbeat_period_s)?;
        pos("fc_heartbeat_timeout_s", self.fc_heartbeat_timeout_s)?;
        if let Some(s) = self.link_silence_timeout_s {
            pos("link_silence_timeout_s", s)?;
        }
        pos("connect_timeout_s", self.connect_timeout_s)?;
        pos("command_timeout_s", self.command_timeout_s)?;
        pos("confirm_timeout_s", self.confirm_timeout_s)?;
        pos("stream.decision_timeout_s", self.stream.decision_timeout_s)?;
        let r = self.stream.rate_hz;
        if !(r.is_finite() && r > 2.0 && r <= 50.0) {
            return Err(ConfigError::Field {
                field: "stream.rate_hz",
                value: r.to_string(),
                why: "must be above 2 Hz (offboard needs > 2 Hz) and at most 50 Hz",
            });
        }
        if let Some(p) = self.stream.realtime_priority {
            if !(1..=99).contains(&p) {
                return Err(ConfigError::Field {
                    field: "stream.realtime_priority",
                    value: p.to_string(),
                    why: "must be 1..=99 (SCHED_FIFO priority)",
                });
            }
        }
        if self.command_retries > 20 {
            return Err(ConfigError::Field {
                field: "command_retries",
                value: self.command_retries.to_string(),
                why: "must be at most 20",
            });
        }
        let t = self.takeoff_altitude_m;
        if !(t.is_finite() && t >= self.limits.min_altitude_m && t <= self.limits.max_altitude_m) {
            return Err(ConfigError::Field {
                field: "takeoff_altitude_m",
                value: t.to_string(),
                why: "must lie inside the limits' altitude band",
            });
        }
        if let Some(o) = self.ekf_origin {
            if !(o.lat_deg.abs() <= 90.0 && o.lon_deg.abs() <= 180.0 && o.alt_m.is_finite()) {
                return Err(ConfigError::Field {
                    field: "ekf_origin",
                    value: format!("{o:?}"),
                    why: "latitude within ±90°, longitude within ±180°, finite altitude",
                });
            }
        }
        self.limits.validate()?;
        Ok(())
    }

    /// Seconds as a [`Duration`].
    pub(crate) fn secs(s: f64) -> Duration {
        Duration::from_secs_f64(s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn addresses_parse_and_print() {
        for s in
            ["udpin:0.0.0.0:14540", "udpout:127.0.0.1:14580", "tcpout:localhost:5760", "serial:/dev/ttyUSB0:921600"]
        {
            let a: LinkAddress = s.parse().unwrap();
            assert_eq!(a.to_string(), s);
        }
        assert!(matches!("udp:1.2.3.4:5".parse::<LinkAddress>(), Err(AddressError::Scheme(_))));
        assert!(matches!("udpout:1.2.3.4".parse::<LinkAddress>(), Err(AddressError::Port(_))));
        assert!(matches!("udpout:1.2.3.4:99999".parse::<LinkAddress>(), Err(AddressError::Port(_))));
        assert!(matches!("serial:/dev/ttyS0:fast".parse::<LinkAddress>(), Err(AddressError::Baud(_))));
        assert!("nonsense".parse::<LinkAddress>().is_err());
    }

    #[test]
    fn signing_key_formats() {
        let hex = "00112233445566778899aabbccddeeff00112233445566778899aabbccddeeff\n";
        let s = Signing::from_key_bytes(hex.as_bytes(), 3).unwrap();
        assert_eq!(s.key[1], 0x11);
        assert_eq!(s.link_id, 3);
        assert!(Signing::from_key_bytes(&[7u8; 32], 0).is_ok());
        let e = Signing::from_key_bytes(b"short", 0).unwrap_err();
        assert!(e.contains("5 bytes"));
        assert!(!format!("{s:?}").contains("17"), "Debug must not print the key");
    }

    #[test]
    fn the_example_config_parses_and_validates() {
        let p = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("bridge.example.toml");
        let c = BridgeConfig::from_toml_file(&p).unwrap();
        assert_eq!(c.address, LinkAddress::UdpIn("0.0.0.0:14540".into()));
        assert_eq!(c, BridgeConfig::new(c.address.clone()), "the example documents the defaults");
        let e = BridgeConfig::from_toml_file(std::path::Path::new("/nonexistent/bridge.toml")).unwrap_err();
        assert!(e.to_string().contains("/nonexistent/bridge.toml"), "{e}");
    }

    #[test]
    fn toml_round_trip_and_validation() {
        let mut c = BridgeConfig::new("udpout:127.0.0.1:14580".parse().unwrap());
        c.ekf_origin = Some(GeoPoint { lat_deg: 47.4, lon_deg: 8.5, alt_m: 400.0 });
        let text = toml::to_string(&c).unwrap();
        let back: BridgeConfig = toml::from_str(&text).unwrap();
        assert_eq!(back, c);
        assert!(c.validate().is_ok());
        c.stream.realtime_priority = Some(0);
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("stream.realtime_priority"), "{e}");
        c.stream.realtime_priority = Some(50);
        assert!(c.validate().is_ok());
        c.stream.rate_hz = 2.0;
        let e = c.validate().unwrap_err().to_string();
        assert!(e.contains("stream.rate_hz"), "{e}");
        let bad = toml::from_str::<BridgeConfig>("address = \"udpout:x:1\"\nbogus = 1\n");
        assert!(bad.is_err());
        let minimal: BridgeConfig = toml::from_str("address = \"tcpout:127.0.0.1:5760\"\n").unwrap();
        assert_eq!(minimal.stream.rate_hz, 20.0);
    }
}
