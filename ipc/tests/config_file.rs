//! An `iceoryx2.toml` in `./config/` of the working directory (where
//! iceoryx2 looks by default, and where this repository keeps its own
//! configuration) is never read: the transport builds its config in code.
//!
//! It changes the working directory of the whole test process while it runs;
//! the other tests of this binary use absolute paths only.

use std::time::Duration;

use crate::common::TestPrefix;
use flowbound_ipc::{IpcNode, list_shm};
use flowbound_messages::SensorFrame;

#[test]
fn a_config_file_in_the_working_directory_is_ignored() {
    let dir = std::env::temp_dir().join(format!("flowbound-ipc-cfg-{}", std::process::id()));
    std::fs::create_dir_all(dir.join("config")).unwrap();
    let decoy = "WRONGdecoy_";
    std::fs::write(
        dir.join("config/iceoryx2.toml"),
        format!("[global]\nprefix = \"{decoy}\"\n"),
    )
    .unwrap();
    let old_cwd = std::env::current_dir().unwrap();
    std::env::set_current_dir(&dir).unwrap();

    let prefix = TestPrefix::new("cfg");
    {
        let node = IpcNode::new(&prefix.config, "cfg").unwrap();
        assert_eq!(node.prefix(), prefix.config.prefix);
        let mut tx = node.sender::<SensorFrame>().unwrap();
        let mut rx = node.receiver::<SensorFrame>().unwrap();
        tx.send(&SensorFrame::default()).unwrap();
        assert!(rx.wait(Duration::from_millis(100)).unwrap().is_some());
        assert!(!list_shm(&prefix.config.prefix).unwrap().is_empty());
        assert!(
            list_shm(decoy).unwrap().is_empty(),
            "the decoy config was used"
        );
    }
    prefix.finish();
    std::env::set_current_dir(old_cwd).unwrap();
    std::fs::remove_dir_all(&dir).unwrap();
}
