//! Finds and removes what dead runs of flowbound left behind.
//!
//! Every run's iceoryx2 prefix names the process that made it
//! (`fb<tag>_<pid>_<time>_<n>_`, see [`flowbound_ipc::fresh_prefix`]). A
//! launcher that is SIGKILLed cannot remove its run's shared memory; its
//! stages stop (they watch it), but the run's files in `/dev/shm` and the
//! iceoryx2 folder stay. Each launch therefore looks for prefixes whose
//! owner process no longer exists and removes all their files, saying what
//! it removed. A prefix whose owner is alive is never touched, so concurrent
//! runs (and tests) are safe.

use std::collections::BTreeMap;
use std::path::Path;

pub use flowbound_rundir::Removed;

/// The flowbound prefix a file name starts with, and the pid in it:
/// `fb` + up to 8 letters/digits + `_<hex pid>_<hex>_<hex>_`.
pub fn parse_prefix(name: &str) -> Option<(String, u32)> {
    let rest = name.strip_prefix("fb")?;
    let mut parts = rest.splitn(5, '_');
    let tag = parts.next()?;
    if tag.len() > 8 || !tag.bytes().all(|b| b.is_ascii_alphanumeric()) {
        return None;
    }
    let hex = |s: &str| !s.is_empty() && s.len() <= 16 && s.bytes().all(|b| b.is_ascii_hexdigit());
    let (pid, time, n) = (parts.next()?, parts.next()?, parts.next()?);
    // The prefix ends with '_': a fourth separator must follow `n`.
    parts.next()?;
    if !(hex(pid) && hex(time) && hex(n)) {
        return None;
    }
    let value = u32::from_str_radix(pid, 16).ok()?;
    Some((format!("fb{tag}_{pid}_{time}_{n}_"), value))
}

/// Whether process `pid` exists.
pub fn alive(pid: u32) -> bool {
    if pid == 0 || pid > i32::MAX as u32 {
        return false;
    }
    // SAFETY: signal 0 only checks for existence and permission.
    let rc = unsafe { libc::kill(pid as libc::pid_t, 0) };
    rc == 0 || std::io::Error::last_os_error().raw_os_error() == Some(libc::EPERM)
}

fn collect(dir: &Path, recurse: bool, found: &mut BTreeMap<String, u32>) {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for entry in entries.flatten() {
        let Ok(ft) = entry.file_type() else { continue };
        if ft.is_dir() {
            if recurse {
                collect(&entry.path(), recurse, found);
            }
        } else if let Some((prefix, pid)) = parse_prefix(&entry.file_name().to_string_lossy()) {
            found.insert(prefix, pid);
        }
    }
}

/// The prefixes with files in `/dev/shm` or the iceoryx2 folder whose owner
/// process is gone.
pub fn dead_prefixes() -> Vec<(String, u32)> {
    let mut found = BTreeMap::new();
    collect(Path::new(flowbound_ipc::SHM_DIR), false, &mut found);
    collect(&flowbound_ipc::iceoryx_root(), true, &mut found);
    found.into_iter().filter(|(_, pid)| !alive(*pid)).collect()
}

/// Removes every file of every dead run; returns what was removed.
pub fn clean_dead_runs() -> Vec<Removed> {
    dead_prefixes()
        .into_iter()
        .filter_map(|(prefix, pid)| {
            let files = flowbound_ipc::remove_shm(&prefix).ok()?;
            Some(Removed { prefix, pid, files })
        })
        .filter(|r| r.files > 0)
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_our_prefixes_only() {
        let p = flowbound_ipc::fresh_prefix("fb");
        let (prefix, pid) = parse_prefix(&format!("{p}iox2_abc.service")).unwrap();
        assert_eq!(prefix, p);
        assert_eq!(pid, std::process::id());
        assert_eq!(
            parse_prefix("fbfb_1f_2_3_x"),
            Some(("fbfb_1f_2_3_".into(), 0x1f))
        );
        assert_eq!(parse_prefix("fbfb_1f_2_3"), None);
        assert_eq!(parse_prefix("iox2_fbfb_1f_2_3_"), None);
        assert_eq!(parse_prefix("fbtoolongtag_1_2_3_"), None);
        assert_eq!(parse_prefix("fbx_zz_2_3_"), None);
    }

    #[test]
    fn liveness() {
        assert!(alive(std::process::id()));
        assert!(!alive(0));
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let pid = child.id();
        child.wait().unwrap();
        assert!(!alive(pid));
    }

    #[test]
    fn removes_a_dead_runs_files_and_keeps_a_live_ones() {
        let mut child = std::process::Command::new("true").spawn().unwrap();
        let dead_pid = child.id();
        child.wait().unwrap();
        let dead = format!("fbtest_{dead_pid:x}_1_0_");
        let live = flowbound_ipc::fresh_prefix("test");
        let dead_file = Path::new(flowbound_ipc::SHM_DIR).join(format!("{dead}iox2_x"));
        let live_file = Path::new(flowbound_ipc::SHM_DIR).join(format!("{live}iox2_x"));
        std::fs::write(&dead_file, b"x").unwrap();
        std::fs::write(&live_file, b"x").unwrap();
        let removed = clean_dead_runs();
        assert!(
            removed
                .iter()
                .any(|r| r.prefix == dead && r.pid == dead_pid && r.files == 1)
        );
        assert!(!dead_file.exists());
        assert!(live_file.exists());
        std::fs::remove_file(live_file).unwrap();
    }
}
