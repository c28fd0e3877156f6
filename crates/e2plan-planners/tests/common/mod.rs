//! Helpers shared by the integration tests.

/// burn's random numbers come from one generator per device, shared by the tests of a test
/// binary, which run in parallel: each test that seeds it holds this lock from seeding to its
/// end, so its random draws do not depend on how the others interleave.
pub fn serial() -> std::sync::MutexGuard<'static, ()> {
    static LOCK: std::sync::Mutex<()> = std::sync::Mutex::new(());
    LOCK.lock().unwrap_or_else(|poisoned| poisoned.into_inner())
}
