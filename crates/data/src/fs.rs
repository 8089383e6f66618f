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
