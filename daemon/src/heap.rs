//! The daemon's heap after a burst: freed memory handed back to the system.

/// Gives the heap's free memory back to the system (glibc `malloc_trim(0)`, every arena):
/// called when clients have left, so that the memory of their ended episodes (STAC
/// workspaces, recording buffers, freed by then) does not stay in the daemon's RSS after a
/// burst. Off the check path (the liveness thread); the check path allocates nothing, so the
/// arena locks it takes for a few milliseconds delay no check.
pub fn give_memory_back() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only walks and releases the allocator's own free memory.
    unsafe {
        libc::malloc_trim(0);
    }
}
