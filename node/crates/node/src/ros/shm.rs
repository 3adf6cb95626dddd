//! Free space of a filesystem (for `/dev/shm`, where iceoryx2 keeps its shared memory).

/// Bytes an unprivileged process may still allocate on the filesystem holding `dir`.
pub fn free_bytes(dir: &str) -> Option<u64> {
    let path = std::ffi::CString::new(dir).ok()?;
    let mut st = std::mem::MaybeUninit::<libc::statvfs>::zeroed();
    // SAFETY: `path` is a NUL-terminated string and `st` points to writable memory of the
    // right type; statvfs only writes into it.
    let rc = unsafe { libc::statvfs(path.as_ptr(), st.as_mut_ptr()) };
    if rc != 0 {
        return None;
    }
    // SAFETY: statvfs returned 0, so it filled the struct (all plain integers; zeroed
    // memory was already a valid value).
    let st = unsafe { st.assume_init() };
    // Both are 64-bit on the Linux targets this runs on (the casts are for the others).
    #[allow(clippy::unnecessary_cast, clippy::useless_conversion)]
    Some((st.f_bavail as u64).saturating_mul(st.f_frsize as u64))
}

#[cfg(test)]
mod tests {
    #[test]
    fn tmp_has_free_space_and_a_missing_dir_has_none() {
        assert!(super::free_bytes("/tmp").is_some_and(|b| b > 0));
        assert_eq!(super::free_bytes("/no/such/dir"), None);
    }
}
