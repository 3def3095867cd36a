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
    /// /dev/shm (or below /tmp/iceoryx2). Call after every port is dropped.
    pub fn finish(self) -> usize {
        let prefix = self.config.prefix.clone();
        let before = list_shm(&prefix).expect("list");
        let removed = remove_shm(&prefix).expect("remove_shm");
        assert_eq!(removed, before.len(), "removed {removed} of {before:?}");
        let left = list_shm(&prefix).expect("list");
        assert!(left.is_empty(), "left behind: {left:?}");
        let shm_left: Vec<_> = std::fs::read_dir("/dev/shm")
            .unwrap()
            .filter_map(|e| e.ok())
            .filter(|e| e.file_name().to_string_lossy().starts_with(&prefix))
            .map(|e| e.path())
            .collect();
        assert!(shm_left.is_empty(), "left in /dev/shm: {shm_left:?}");
        removed
    }
}

impl Drop for TestPrefix {
    fn drop(&mut self) {
        let _ = remove_shm(&self.config.prefix);
    }
}
