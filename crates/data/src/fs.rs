//! What the filesystem holding a path says of itself: its type (for the
//! network filesystems where SQLite is unsafe) and the room left on it.

use std::path::Path;

/// statfs's type (magic number) of the filesystem holding `path`; `None`
/// where the system does not say.
#[cfg(target_os = "linux")]
pub fn fs_type(path: &Path) -> Option<i64> {
    let c = c_path(path)?;
    // SAFETY: `c` is a NUL-terminated path and `st` a writable statfs.
    let mut st: libc::statfs = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::statfs(c.as_ptr(), &mut st) };
    (r == 0).then_some(st.f_type as i64)
}

#[cfg(not(target_os = "linux"))]
pub fn fs_type(_: &Path) -> Option<i64> {
    None
}

/// Bytes an unprivileged writer may still add to the filesystem holding
/// `path` (statvfs: available blocks × fragment size); `None` where the
/// system does not say, or reports no size at all (as some FUSE mounts
/// do). A user's or project's quota is not seen.
#[cfg(unix)]
pub fn available_bytes(path: &Path) -> Option<u64> {
    let c = c_path(path)?;
    // SAFETY: `c` is a NUL-terminated path and `st` a writable statvfs.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    let r = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (r == 0 && st.f_blocks > 0).then(|| (st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

#[cfg(not(unix))]
pub fn available_bytes(_: &Path) -> Option<u64> {
    None
}

/// Whether an I/O error says the disk (or a quota) is full: room made,
/// the same write can succeed.
pub fn is_full(e: &std::io::Error) -> bool {
    matches!(
        e.kind(),
        std::io::ErrorKind::StorageFull | std::io::ErrorKind::QuotaExceeded
    )
}

#[cfg(unix)]
fn c_path(path: &Path) -> Option<std::ffi::CString> {
    use std::os::unix::ffi::OsStrExt;
    std::ffi::CString::new(path.as_os_str().as_bytes()).ok()
}

/// Which way [`size_text`] rounds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Rounding {
    /// Never understates (room needed, room to free).
    Up,
    /// Never overstates (room free).
    Down,
}

/// `bytes` in decimal units for a person (GB, MB, kB), rounded `way` at
/// the digit shown.
pub fn size_text(bytes: f64, way: Rounding) -> String {
    let r = |x: f64| match way {
        Rounding::Up => x.ceil(),
        Rounding::Down => x.floor(),
    };
    match bytes {
        b if b >= 1e9 => format!("{:.1} GB", r(b / 1e8) / 10.0),
        b if b >= 1e7 => format!("{:.0} MB", r(b / 1e6)),
        b if b >= 1e6 => format!("{:.1} MB", r(b / 1e5) / 10.0),
        b => format!("{:.0} kB", r(b / 1e3)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sizes_round_the_way_asked_at_the_digit_shown() {
        assert_eq!(size_text(100.0, Rounding::Up), "1 kB");
        assert_eq!(size_text(100.0, Rounding::Down), "0 kB");
        assert_eq!(size_text(1_234_567.0, Rounding::Up), "1.3 MB");
        assert_eq!(size_text(1_234_567.0, Rounding::Down), "1.2 MB");
        assert_eq!(size_text(372_000_001.0, Rounding::Up), "373 MB");
        assert_eq!(size_text(372_999_999.0, Rounding::Down), "372 MB");
        assert_eq!(size_text(17.45e9, Rounding::Up), "17.5 GB");
        assert_eq!(size_text(17.45e9, Rounding::Down), "17.4 GB");
        assert_eq!(size_text(2e9, Rounding::Up), "2.0 GB");
    }
}
