//! Helpers shared by the integration tests.

use flowbound_ipc::{IpcConfig, list_shm, remove_shm};

/// A fresh prefix for one test; removes its resources on drop (also when the
/// test panics), so a failing test leaves nothing behind.
pub struct TestPrefix {
    pub config: IpcConfig,
}

impl TestPrefix {
    pub fn new(tag: &str) -> Self {
        TestPrefix {
            config: IpcConfig::fresh(tag),
        }
    }

    /// Removes the prefix's files and asserts that nothing is left in
    /// /dev/shm or below /tmp/iceoryx2 (`list_shm`, the one way every test
    /// and the launcher look). Call after every port is dropped.
    pub fn finish(self) -> usize {
        let prefix = self.config.prefix.clone();
        let before = list_shm(&prefix).expect("list");
        let removed = remove_shm(&prefix).expect("remove_shm");
        assert_eq!(removed, before.len(), "removed {removed} of {before:?}");
        let left = list_shm(&prefix).expect("list");
        assert!(left.is_empty(), "left behind: {left:?}");
        removed
    }
}

impl Drop for TestPrefix {
    fn drop(&mut self) {
        let _ = remove_shm(&self.config.prefix);
    }
}
