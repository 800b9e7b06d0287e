//! Starts the pymavlink flight-controller emulator (`tests/fc_emulator.py`) on a loopback
//! ephemeral port and talks to it over stdin/stdout, with timeouts everywhere.
#![allow(dead_code)]

use std::io::{BufRead, BufReader, Write};
use std::path::PathBuf;
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::mpsc::{Receiver, RecvTimeoutError};
use std::time::{Duration, Instant};

/// The Python with pymavlink: `AERODPO_PYTHON`, else `<workspace>/.venv/bin/python`.
pub fn python() -> PathBuf {
    let candidates: Vec<PathBuf> = std::env::var_os("AERODPO_PYTHON")
        .map(PathBuf::from)
        .into_iter()
        .chain(std::iter::once(PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python")))
        .collect();
    for p in &candidates {
        let ok = Command::new(p)
            .args(["-c", "import pymavlink"])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .status()
            .map(|s| s.success())
            .unwrap_or(false);
        if ok {
            return p.clone();
        }
    }
    panic!(
        "these tests need Python with pymavlink (an independent MAVLink implementation) and found none in {candidates:?}.\n\
         Run `./run test` from the workspace root: it creates .venv from tests/python-requirements.txt \
         and sets AERODPO_PYTHON."
    );
}

/// A Python peer speaking one JSON object per line on stdin/stdout.
pub struct JsonPeer {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<String>,
    what: &'static str,
}

impl JsonPeer {
    /// Starts `tests/<script>` with `args`; returns it and its first line as JSON (waiting
    /// up to `first_within`).
    pub fn spawn(
        what: &'static str,
        script: &str,
        args: &[&str],
        first_within: Duration,
    ) -> (JsonPeer, serde_json::Value) {
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests").join(script);
        let mut child = Command::new(python())
            .arg("-u")
            .arg(&script)
            .args(args)
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::inherit())
            .spawn()
            .unwrap_or_else(|e| panic!("start the {what} {}: {e}", script.display()));
        let stdin = child.stdin.take().expect("stdin");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, rx) = std::sync::mpsc::channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        let peer = JsonPeer { child, stdin, lines: rx, what };
        let first =
            peer.line(first_within).unwrap_or_else(|| panic!("the {what} printed nothing within {first_within:?}"));
        let v = serde_json::from_str(&first).unwrap_or_else(|e| panic!("the {what}'s first line {first:?}: {e}"));
        (peer, v)
    }

    fn line(&self, timeout: Duration) -> Option<String> {
        match self.lines.recv_timeout(timeout) {
            Ok(l) => Some(l),
            Err(RecvTimeoutError::Timeout) | Err(RecvTimeoutError::Disconnected) => None,
        }
    }

    /// Sends one command line.
    pub fn send(&mut self, cmd: &str) {
        writeln!(self.stdin, "{cmd}").unwrap_or_else(|e| panic!("write to the {}: {e}", self.what));
        self.stdin.flush().expect("flush");
    }

    /// Asks for and returns the report (≤ 10 s).
    pub fn report(&mut self) -> serde_json::Value {
        self.send("report");
        let deadline = Instant::now() + Duration::from_secs(10);
        while Instant::now() < deadline {
            if let Some(l) = self.line(Duration::from_millis(200)) {
                if let Ok(v) = serde_json::from_str::<serde_json::Value>(&l) {
                    if let Some(r) = v.get("report") {
                        return r.clone();
                    }
                }
            }
        }
        panic!("no report from the {} within 10 s", self.what);
    }
}

impl Drop for JsonPeer {
    fn drop(&mut self) {
        let _ = writeln!(self.stdin, "quit");
        let deadline = Instant::now() + Duration::from_secs(2);
        while Instant::now() < deadline {
            if let Ok(Some(_)) = self.child.try_wait() {
                return;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// A running flight-controller emulator (`tests/fc_emulator.py`).
pub struct Emu {
    peer: JsonPeer,
    /// The loopback port it listens on.
    pub port: u16,
    /// The pseudo-terminal standing in for a UART (`--transport serial`).
    pub device: Option<String>,
}

impl Emu {
    /// Starts `fc_emulator.py` with `args` and waits (≤ 20 s) for its port.
    pub fn spawn(args: &[&str]) -> Emu {
        let (peer, v) = JsonPeer::spawn("emulator", "fc_emulator.py", args, Duration::from_secs(20));
        let port = v["port"].as_u64().expect("port") as u16;
        Emu { peer, port, device: v["device"].as_str().map(str::to_string) }
    }

    /// Sends one command line.
    pub fn send(&mut self, cmd: &str) {
        self.peer.send(cmd)
    }

    /// Asks for and returns the report (≤ 10 s).
    pub fn report(&mut self) -> serde_json::Value {
        self.peer.report()
    }

    /// `udpout:` / `tcpout:` address of the emulator for the bridge.
    pub fn udp(&self) -> String {
        format!("udpout:127.0.0.1:{}", self.port)
    }

    /// `tcpout:` address.
    pub fn tcp(&self) -> String {
        format!("tcpout:127.0.0.1:{}", self.port)
    }
}

/// Index of the first event whose text starts with `prefix`.
pub fn event_index(report: &serde_json::Value, prefix: &str) -> Option<usize> {
    report["events"].as_array()?.iter().position(|e| e[1].as_str().is_some_and(|s| s.starts_with(prefix)))
}

/// Polls `f` every 20 ms for up to `timeout` (wall clock).
pub fn eventually(timeout: Duration, mut f: impl FnMut() -> bool) -> bool {
    let deadline = Instant::now() + timeout;
    while Instant::now() < deadline {
        if f() {
            return true;
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    f()
}
