//! The force sensor read from a real pseudo-terminal, as from a
//! microcontroller on a serial port.

use std::io::Write;
use std::time::{Duration, Instant};

use mdqn_naoqi::fsr::ForceSensor;
use serialport::SerialPort;

fn wait_for(mut f: impl FnMut() -> bool) {
    let t = Instant::now();
    while !f() {
        assert!(t.elapsed() < Duration::from_secs(5), "timed out");
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn readings_arrive_from_a_serial_port_and_bad_lines_are_counted() {
    let (mut master, slave) = serialport::TTYPort::pair().expect("a pseudo-terminal pair");
    let name = slave.name().expect("the pty's name");
    let fsr = ForceSensor::open(&name, 9600).unwrap();
    master.write_all(b"0\n2.5\nnoise\n57\n").unwrap();
    wait_for(|| fsr.latest().map(|(v, _)| v) == Some(57.0));
    assert_eq!(fsr.peak().unwrap(), Some(57.0));
    assert_eq!(fsr.bad_lines(), 1);
    fsr.reset_peak();
    assert_eq!(fsr.peak().unwrap(), None);
    master.write_all(b"12\r\n").unwrap();
    wait_for(|| fsr.peak().unwrap() == Some(12.0));
    drop(slave);
}

#[test]
fn a_sensor_that_goes_away_is_an_error_naming_it() {
    let fsr = ForceSensor::from_reader("/dev/ttyACM9", &b"40\n"[..]);
    wait_for(|| fsr.peak().is_err());
    let e = fsr.peak().unwrap_err().to_string();
    assert!(e.contains("/dev/ttyACM9") && e.contains("closed"), "{e}");
    assert!(ForceSensor::open("/dev/does-not-exist", 9600)
        .err()
        .unwrap()
        .to_string()
        .contains("/dev/does-not-exist"));
}
