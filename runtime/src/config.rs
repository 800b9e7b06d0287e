//! `fly.toml`: everything `aerodpo-fly run` needs, parsed and validated at the edge.
//!
//! See `configs/fly.example.toml` for a documented example.

use crate::decision_loop::{LoopLimits, Mission};
use crate::llama::{CacheType, DecodeMode, FlashAttention, LlamaConfig, MAX_ACTION_DRAFTS};
use aerodpo_core::{DirectionHint, FrameLayout, Ned, UserTurn, MAX_EPISODE_STEPS};
use serde::Deserialize;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// The whole file.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlyConfig {
    /// The policy.
    pub model: ModelSection,
    /// The camera.
    pub camera: CameraSection,
    /// The flight-controller link.
    pub mavlink: MavlinkSection,
    /// The mission.
    pub mission: MissionSection,
    /// Limits.
    #[serde(default)]
    pub limits: LimitsSection,
}

/// `[model]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelSection {
    /// Model directory (model.gguf, mmproj.gguf, adapter*.gguf); relative to the config file.
    pub dir: PathBuf,
    /// Decoder threads (default: physical cores).
    #[serde(default)]
    pub threads: Option<u32>,
    /// Prompt threads (default: physical cores).
    #[serde(default)]
    pub threads_batch: Option<u32>,
    /// Layers on the GPU (needs a `cuda` build).
    #[serde(default)]
    pub gpu_layers: u32,
    /// Context length.
    #[serde(default = "default_ctx")]
    pub context: u32,
    /// `fast` or `plain`.
    #[serde(default)]
    pub decode: DecodeMode,
    /// Fast path: earlier actions kept as drafts (see `LlamaConfig::action_drafts`).
    #[serde(default = "default_drafts")]
    pub action_drafts: usize,
    /// Flash attention in the decoder: `auto`, `on` or `off`.
    #[serde(default)]
    pub flash_attn: FlashAttention,
    /// KV cache element type of K (`f16`, `q8_0`, …).
    #[serde(default)]
    pub cache_type_k: CacheType,
    /// KV cache element type of V (quantized types need flash attention).
    #[serde(default)]
    pub cache_type_v: CacheType,
    /// Fast path: the image, the text after it and the draft in one decoder call (where exact).
    #[serde(default = "yes")]
    pub merge_image_text: bool,
    /// LoRA scale per adapter file name.
    #[serde(default)]
    pub adapter_scales: BTreeMap<String, f32>,
}

fn default_ctx() -> u32 {
    2048
}

fn yes() -> bool {
    true
}

fn default_drafts() -> usize {
    LlamaConfig::default().action_drafts
}

/// `[camera]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    /// iceoryx2 service name.
    #[serde(default = "default_service")]
    pub service: String,
    /// Side of one square view, px (the mosaic is `view_size × 2·view_size`).
    pub view_size: u32,
    /// Whether frames carry depth.
    #[serde(default)]
    pub depth: bool,
}

fn default_service() -> String {
    aerodpo_core::CAMERA_SERVICE.to_string()
}

/// Autopilot flavour.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Deserialize, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Autopilot {
    /// PX4 offboard.
    Px4,
    /// ArduPilot Copter guided.
    Ardupilot,
}

/// `[mavlink]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MavlinkSection {
    /// Link address: `udpin:HOST:PORT`, `udpout:HOST:PORT`, `tcpout:HOST:PORT`, `serial:DEVICE:BAUD`.
    pub address: String,
    /// `px4` or `ardupilot`.
    pub autopilot: Autopilot,
    /// Our system id (1..=255).
    #[serde(default = "default_sysid")]
    pub system_id: u8,
    /// Our component id.
    #[serde(default = "default_compid")]
    pub component_id: u8,
    /// Setpoint stream rate, Hz (the bridge streams at this rate whatever inference does).
    #[serde(default = "default_rate")]
    pub setpoint_hz: f32,
    /// Hex-encoded 32-byte signing key, if the link is signed.
    #[serde(default)]
    pub signing_key_hex: Option<String>,
}

fn default_sysid() -> u8 {
    245
}
fn default_compid() -> u8 {
    191
}
fn default_rate() -> f32 {
    20.0
}

/// `[mission]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct MissionSection {
    /// Target `[north, east, down]`, m, local NED.
    pub target_ned: [f32; 3],
    /// Object description for the prompt.
    pub description: String,
}

/// The clock every timeout of the runtime (decision deadline, stall landing, frame wait,
/// settle wait) and of its bridge (stream rate, heartbeats, failsafes, command waits) runs on.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Deserialize, serde::Serialize)]
#[serde(rename_all = "snake_case")]
pub enum ClockKind {
    /// The monotonic wall clock (a real vehicle).
    #[default]
    Wall,
    /// The flight controller's `time_boot_ms` (SYSTEM_TIME, ATTITUDE, LOCAL_POSITION_NED…):
    /// simulated time in hardware-in-the-loop, at whatever speed the simulator runs.
    FlightController,
}

/// `[limits]`.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LimitsSection {
    /// What every timeout below is measured on.
    pub clock: ClockKind,
    /// Decision deadline, ms; past it the vehicle holds.
    pub decision_timeout_ms: u64,
    /// A decision still running this long after its deadline lands the vehicle, ms (0: never).
    pub stall_land_ms: u64,
    /// Frame wait, ms.
    pub frame_timeout_ms: u64,
    /// Consecutive missed frames before the loop ends.
    pub max_missed_frames: u32,
    /// Time allowed for one primitive, ms.
    pub settle_timeout_ms: u64,
    /// Steps per episode.
    pub max_steps: u32,
    /// Highest target altitude, m.
    pub max_altitude_m: f32,
    /// Geofence radius around the start, m.
    pub geofence_radius_m: f32,
}

impl Default for LimitsSection {
    fn default() -> Self {
        let l = LoopLimits::default();
        LimitsSection {
            clock: ClockKind::Wall,
            decision_timeout_ms: l.decision_timeout.as_millis() as u64,
            stall_land_ms: l.stall_land_timeout.map_or(0, |d| d.as_millis() as u64),
            frame_timeout_ms: l.frame_timeout.as_millis() as u64,
            max_missed_frames: l.max_missed_frames,
            settle_timeout_ms: l.settle_timeout.as_millis() as u64,
            max_steps: l.max_steps,
            max_altitude_m: l.max_altitude_m,
            geofence_radius_m: l.geofence_radius_m,
        }
    }
}

/// Why a config was rejected.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: PathBuf,
        /// The OS error.
        source: std::io::Error,
    },
    /// The TOML is malformed or has unknown/missing keys.
    #[error("{path}: {message}")]
    Parse {
        /// The file.
        path: PathBuf,
        /// The parser's message (with line and column).
        message: String,
    },
    /// A value is out of range.
    #[error("{path}: {key} {problem}")]
    Invalid {
        /// The file.
        path: PathBuf,
        /// The key, e.g. `limits.max_steps`.
        key: &'static str,
        /// What is wrong.
        problem: String,
    },
}

impl FlyConfig {
    /// Reads and validates `path`; relative paths inside are resolved against its folder.
    pub fn load(path: &Path) -> Result<Self, ConfigError> {
        let text =
            std::fs::read_to_string(path).map_err(|e| ConfigError::Read { path: path.to_path_buf(), source: e })?;
        let mut c = Self::parse(&text, path)?;
        if c.model.dir.is_relative() {
            if let Some(base) = path.parent() {
                c.model.dir = base.join(&c.model.dir);
            }
        }
        Ok(c)
    }

    /// Parses and validates TOML text (`path` only names it in errors).
    pub fn parse(text: &str, path: &Path) -> Result<Self, ConfigError> {
        let c: FlyConfig = toml::from_str(text)
            .map_err(|e| ConfigError::Parse { path: path.to_path_buf(), message: e.to_string() })?;
        c.validate(path)?;
        Ok(c)
    }

    fn validate(&self, path: &Path) -> Result<(), ConfigError> {
        let bad =
            |key: &'static str, problem: String| Err(ConfigError::Invalid { path: path.to_path_buf(), key, problem });
        for (key, v) in [("model.threads", self.model.threads), ("model.threads_batch", self.model.threads_batch)] {
            if let Some(t) = v {
                if t == 0 || t > 256 {
                    return bad(key, format!("is {t}; use 1..=256 or leave it out for the physical core count"));
                }
            }
        }
        if !(64..=1 << 20).contains(&self.model.context) {
            return bad("model.context", format!("is {}; use 64..=1048576", self.model.context));
        }
        if self.model.action_drafts > MAX_ACTION_DRAFTS {
            return bad("model.action_drafts", format!("is {}; use 0..={MAX_ACTION_DRAFTS}", self.model.action_drafts));
        }
        if self.model.cache_type_v.is_quantized() && self.model.flash_attn == FlashAttention::Off {
            return bad(
                "model.cache_type_v",
                format!(
                    "is {}, which needs flash attention; set flash_attn to auto or on, or use f16",
                    self.model.cache_type_v.name()
                ),
            );
        }
        for (name, s) in &self.model.adapter_scales {
            if !s.is_finite() {
                return bad("model.adapter_scales", format!("{name} = {s} is not finite"));
            }
        }
        if let Err(e) = FrameLayout::mosaic(self.camera.view_size, self.camera.depth) {
            return bad("camera.view_size", e.to_string());
        }
        if self.camera.service.is_empty() || self.camera.service.len() > 200 {
            return bad("camera.service", "must be 1..=200 characters".into());
        }
        validate_address(&self.mavlink.address).or_else(|p| bad("mavlink.address", p))?;
        if self.mavlink.system_id == 0 {
            return bad("mavlink.system_id", "must be 1..=255".into());
        }
        if !(2.5..=200.0).contains(&self.mavlink.setpoint_hz) {
            return bad(
                "mavlink.setpoint_hz",
                format!("is {}; use 2.5..=200 (PX4 needs > 2 Hz)", self.mavlink.setpoint_hz),
            );
        }
        if let Some(k) = &self.mavlink.signing_key_hex {
            if k.len() != 64 || !k.bytes().all(|b| b.is_ascii_hexdigit()) {
                return bad("mavlink.signing_key_hex", "must be 64 hex digits (32 bytes)".into());
            }
        }
        if !self.mission.target_ned.iter().all(|v| v.is_finite()) {
            return bad("mission.target_ned", "must be three finite numbers".into());
        }
        if let Err(e) = UserTurn::new(DirectionHint::StraightAhead, &self.mission.description) {
            return bad("mission.description", e.to_string());
        }
        let l = &self.limits;
        if l.decision_timeout_ms == 0 || l.decision_timeout_ms > 60_000 {
            return bad("limits.decision_timeout_ms", format!("is {}; use 1..=60000", l.decision_timeout_ms));
        }
        if l.stall_land_ms > 600_000 {
            return bad("limits.stall_land_ms", format!("is {}; use 0 (never) or 1..=600000", l.stall_land_ms));
        }
        if l.frame_timeout_ms == 0 || l.frame_timeout_ms > 60_000 {
            return bad("limits.frame_timeout_ms", format!("is {}; use 1..=60000", l.frame_timeout_ms));
        }
        if l.settle_timeout_ms == 0 || l.settle_timeout_ms > 600_000 {
            return bad("limits.settle_timeout_ms", format!("is {}; use 1..=600000", l.settle_timeout_ms));
        }
        if l.max_steps == 0 || l.max_steps > MAX_EPISODE_STEPS {
            return bad("limits.max_steps", format!("is {}; use 1..={MAX_EPISODE_STEPS}", l.max_steps));
        }
        if l.max_missed_frames == 0 {
            return bad("limits.max_missed_frames", "must be at least 1".into());
        }
        if !(l.max_altitude_m.is_finite() && l.max_altitude_m > 0.0) {
            return bad("limits.max_altitude_m", "must be a positive number".into());
        }
        if !(l.geofence_radius_m.is_finite() && l.geofence_radius_m > 0.0) {
            return bad("limits.geofence_radius_m", "must be a positive number".into());
        }
        Ok(())
    }

    /// The policy settings.
    pub fn llama_config(&self) -> LlamaConfig {
        LlamaConfig {
            n_threads: self.model.threads,
            n_threads_batch: self.model.threads_batch,
            n_gpu_layers: self.model.gpu_layers,
            n_ctx: self.model.context,
            adapter_scales: self.model.adapter_scales.clone(),
            mode: self.model.decode,
            action_drafts: self.model.action_drafts,
            flash_attn: self.model.flash_attn,
            cache_type_k: self.model.cache_type_k,
            cache_type_v: self.model.cache_type_v,
            merge_image_text: self.model.merge_image_text,
            ..LlamaConfig::default()
        }
    }

    /// The camera layout.
    pub fn frame_layout(&self) -> FrameLayout {
        // Validated in `parse`.
        FrameLayout::mosaic(self.camera.view_size, self.camera.depth)
            .unwrap_or_else(|_| unreachable!("camera.view_size validated"))
    }

    /// The loop limits.
    pub fn loop_limits(&self) -> LoopLimits {
        let l = &self.limits;
        LoopLimits {
            decision_timeout: Duration::from_millis(l.decision_timeout_ms),
            stall_land_timeout: (l.stall_land_ms > 0).then(|| Duration::from_millis(l.stall_land_ms)),
            frame_timeout: Duration::from_millis(l.frame_timeout_ms),
            max_missed_frames: l.max_missed_frames,
            settle_timeout: Duration::from_millis(l.settle_timeout_ms),
            max_steps: l.max_steps,
            max_altitude_m: l.max_altitude_m,
            geofence_radius_m: l.geofence_radius_m,
        }
    }

    /// The mission.
    pub fn mission(&self) -> Mission {
        let [n, e, d] = self.mission.target_ned;
        Mission { target: Ned::new(n, e, d), description: self.mission.description.clone() }
    }
}

/// Checks a MAVLink address string; the message says what is wrong.
pub fn validate_address(a: &str) -> Result<(), String> {
    let (scheme, rest) = a
        .split_once(':')
        .ok_or_else(|| format!("{a:?} has no scheme (udpin:, udpout:, udpbcast:, tcpin:, tcpout:, serial:)"))?;
    match scheme {
        "udpin" | "udpout" | "udpbcast" | "tcpin" | "tcpout" => {
            let (host, port) = rest.rsplit_once(':').ok_or_else(|| format!("{a:?} needs HOST:PORT after {scheme}:"))?;
            if host.is_empty() {
                return Err(format!("{a:?} has an empty host"));
            }
            match port.parse::<u16>() {
                Ok(p) if p > 0 => Ok(()),
                _ => Err(format!("{a:?} has port {port:?}; use 1..=65535")),
            }
        }
        "serial" => {
            let (dev, baud) = rest.rsplit_once(':').ok_or_else(|| format!("{a:?} needs DEVICE:BAUD after serial:"))?;
            if dev.is_empty() {
                return Err(format!("{a:?} has an empty device"));
            }
            match baud.parse::<u32>() {
                Ok(b) if b > 0 => Ok(()),
                _ => Err(format!("{a:?} has baud rate {baud:?}")),
            }
        }
        s => Err(format!("{a:?} has unknown scheme {s:?} (udpin, udpout, udpbcast, tcpin, tcpout, serial)")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const EXAMPLE: &str = include_str!("../../configs/fly.example.toml");

    #[test]
    fn example_config_parses_and_validates() {
        let c = FlyConfig::parse(EXAMPLE, Path::new("fly.example.toml")).unwrap();
        assert_eq!(c.mavlink.autopilot, Autopilot::Px4);
        assert_eq!(c.camera.service, aerodpo_core::CAMERA_SERVICE);
        assert_eq!(c.loop_limits().max_steps, 200);
        assert_eq!(c.frame_layout().height(), 2 * c.camera.view_size);
        assert!(!c.mission().description.is_empty());
        assert_eq!(c.limits.clock, ClockKind::Wall);
        assert_eq!(c.loop_limits().stall_land_timeout, Some(Duration::from_secs(5)));
    }

    #[test]
    fn attention_and_kv_cache_settings_reach_the_policy() {
        let c = FlyConfig::parse(EXAMPLE, Path::new("fly.example.toml")).unwrap().llama_config();
        assert_eq!(
            (c.flash_attn, c.cache_type_k, c.cache_type_v),
            (FlashAttention::Auto, CacheType::F16, CacheType::F16)
        );
        let text = EXAMPLE
            .replace("flash_attn = \"auto\"", "flash_attn = \"on\"")
            .replace("cache_type_k = \"f16\"", "cache_type_k = \"q8_0\"")
            .replace("cache_type_v = \"f16\"", "cache_type_v = \"q4_0\"");
        let c = FlyConfig::parse(&text, Path::new("x.toml")).unwrap().llama_config();
        assert_eq!(
            (c.flash_attn, c.cache_type_k, c.cache_type_v),
            (FlashAttention::On, CacheType::Q8_0, CacheType::Q4_0)
        );
        // A quantized K cache alone needs no flash attention.
        let text = EXAMPLE
            .replace("flash_attn = \"auto\"", "flash_attn = \"off\"")
            .replace("cache_type_k = \"f16\"", "cache_type_k = \"q8_0\"");
        assert_eq!(FlyConfig::parse(&text, Path::new("x.toml")).unwrap().llama_config().cache_type_k, CacheType::Q8_0);
        assert!(FlyConfig::parse(EXAMPLE, Path::new("x.toml")).unwrap().llama_config().merge_image_text);
        let text = EXAMPLE.replace("merge_image_text = true", "merge_image_text = false");
        assert!(!FlyConfig::parse(&text, Path::new("x.toml")).unwrap().llama_config().merge_image_text);
    }

    #[test]
    fn the_clock_is_chosen_in_the_file() {
        let text = EXAMPLE.replace("clock = \"wall\"", "clock = \"flight_controller\"");
        assert_ne!(text, EXAMPLE, "the example names its clock");
        let c = FlyConfig::parse(&text, Path::new("x.toml")).unwrap();
        assert_eq!(c.limits.clock, ClockKind::FlightController);
        let never =
            FlyConfig::parse(&EXAMPLE.replace("stall_land_ms = 5000", "stall_land_ms = 0"), Path::new("x.toml"))
                .unwrap();
        assert_eq!(never.loop_limits().stall_land_timeout, None);
        let e =
            FlyConfig::parse(&EXAMPLE.replace("clock = \"wall\"", "clock = \"gps\""), Path::new("x.toml")).unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }) && e.to_string().contains("gps"), "{e}");
    }

    #[test]
    fn bad_values_name_their_key() {
        let cases = [
            ("address = \"udpin:0.0.0.0:14540\"", "address = \"udp:0.0.0.0:14540\"", "mavlink.address"),
            ("address = \"udpin:0.0.0.0:14540\"", "address = \"udpin:0.0.0.0:0\"", "mavlink.address"),
            ("view_size = 96", "view_size = 0", "camera.view_size"),
            ("decision_timeout_ms = 500", "decision_timeout_ms = 0", "limits.decision_timeout_ms"),
            ("max_steps = 200", "max_steps = 201", "limits.max_steps"),
            ("stall_land_ms = 5000", "stall_land_ms = 9999999", "limits.stall_land_ms"),
            ("gpu_layers = 0", "gpu_layers = 0\nthreads = 0", "model.threads"),
            ("action_drafts = 16", "action_drafts = 1000", "model.action_drafts"),
            (
                "flash_attn = \"auto\"\ncache_type_k = \"f16\"\ncache_type_v = \"f16\"",
                "flash_attn = \"off\"\ncache_type_k = \"f16\"\ncache_type_v = \"q8_0\"",
                "model.cache_type_v",
            ),
            ("description = \"a red water tower on a flat roof\"", "description = \"  \"", "mission.description"),
        ];
        for (from, to, key) in cases {
            assert!(EXAMPLE.contains(from), "example lacks {from}");
            let text = EXAMPLE.replace(from, to);
            match FlyConfig::parse(&text, Path::new("x.toml")) {
                Err(ConfigError::Invalid { key: k, .. }) => assert_eq!(k, key, "{to}"),
                other => panic!("{to}: expected an invalid {key}, got {other:?}"),
            }
        }
        // Unknown keys and wrong types are parse errors with a position.
        let e =
            FlyConfig::parse(&EXAMPLE.replace("[limits]", "[limits]\nmax_stepz = 3"), Path::new("x.toml")).unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }) && e.to_string().contains("max_stepz"), "{e}");
        let e = FlyConfig::parse(&EXAMPLE.replace("autopilot = \"px4\"", "autopilot = \"inav\""), Path::new("x.toml"))
            .unwrap_err();
        assert!(e.to_string().contains("inav"), "{e}");
        let e =
            FlyConfig::parse(&EXAMPLE.replace("cache_type_k = \"f16\"", "cache_type_k = \"q9\""), Path::new("x.toml"))
                .unwrap_err();
        assert!(matches!(e, ConfigError::Parse { .. }) && e.to_string().contains("q9"), "{e}");
    }
}
