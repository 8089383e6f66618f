//! The original's hand sensor: a force-sensitive resistor read by a
//! microcontroller that prints one reading (0…100) per line on a serial
//! port.

use std::io::{BufRead, BufReader, Read};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use crate::Error;

#[derive(Default)]
struct State {
    peak: Option<f64>,
    latest: Option<(f64, Instant)>,
    bad_lines: u64,
    closed: Option<String>,
}

/// Readings of a force sensor, taken by a background thread.
#[derive(Clone)]
pub struct ForceSensor {
    name: String,
    state: Arc<Mutex<State>>,
}

impl ForceSensor {
    /// Opens a serial port (e.g. `/dev/ttyACM0`) at `baud`.
    pub fn open(path: &str, baud: u32) -> Result<ForceSensor, Error> {
        let port = serialport::new(path, baud)
            .timeout(Duration::from_secs(3600))
            .open()
            .map_err(|e| Error::Peer(path.to_string(), format!("serial port: {e}")))?;
        Ok(ForceSensor::from_reader(path, port))
    }

    /// Reads lines from any byte stream (a serial port, a pipe, a test).
    pub fn from_reader(name: &str, r: impl Read + Send + 'static) -> ForceSensor {
        let state = Arc::new(Mutex::new(State::default()));
        let s = state.clone();
        let label = name.to_string();
        std::thread::spawn(move || {
            let mut lines = BufReader::new(r);
            let mut line = Vec::new();
            loop {
                line.clear();
                match lines.read_until(b'\n', &mut line) {
                    Ok(0) => {
                        s.lock().expect("lock").closed = Some("the port closed".into());
                        return;
                    }
                    Ok(_) => {
                        let text = String::from_utf8_lossy(&line);
                        let mut st = s.lock().expect("lock");
                        match text.trim().parse::<f64>() {
                            Ok(v) if v.is_finite() => {
                                st.latest = Some((v, Instant::now()));
                                st.peak = Some(st.peak.map_or(v, |p| p.max(v)));
                            }
                            _ if text.trim().is_empty() => {}
                            _ => {
                                st.bad_lines += 1;
                                if st.bad_lines <= 3 {
                                    tracing::warn!("{label}: not a reading: {:?}", text.trim());
                                }
                            }
                        }
                    }
                    Err(e) if e.kind() == std::io::ErrorKind::TimedOut => {}
                    Err(e) => {
                        s.lock().expect("lock").closed = Some(e.to_string());
                        return;
                    }
                }
            }
        });
        ForceSensor {
            name: name.to_string(),
            state,
        }
    }

    /// Forgets the peak (at the start of a handshake).
    pub fn reset_peak(&self) {
        self.state.lock().expect("lock").peak = None;
    }

    /// The highest reading since the last reset.
    pub fn peak(&self) -> Result<Option<f64>, Error> {
        let st = self.state.lock().expect("lock");
        if let Some(why) = &st.closed {
            return Err(Error::Peer(
                self.name.clone(),
                format!("force sensor: {why}"),
            ));
        }
        Ok(st.peak)
    }

    /// The latest reading and how old it is.
    pub fn latest(&self) -> Option<(f64, Duration)> {
        self.state
            .lock()
            .expect("lock")
            .latest
            .map(|(v, t)| (v, t.elapsed()))
    }

    /// Lines that were not a number.
    pub fn bad_lines(&self) -> u64 {
        self.state.lock().expect("lock").bad_lines
    }
}
