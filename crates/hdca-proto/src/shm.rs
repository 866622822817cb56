//! A run's files in `/dev/shm`, kept to the run's own user.
//!
//! iceoryx2 0.10.0 creates every shared-memory segment of a run owner-only (mode 0200 while it
//! initialises it, then 0600), except one: the global management segment,
//! `/dev/shm/<prefix><hash>_node.0_10_0.global_mgmt`, which every node opens (or creates, if it is
//! missing) to draw a counter for its id ([`global_segment`] names it). That one it opens with
//! `enable_global_access(true)` (iceoryx2 `src/node/global_management_segment.rs`, line 54), so
//! it gets mode 0666 by an `fchmod` (iceoryx2-cal `src/dynamic_storage/posix_shared_memory.rs`,
//! `FINAL_PERMISSIONS_GLOBAL_ACCESS`, line 85, applied at line 383), whatever the umask, and no
//! config option changes that. Any local user could then write into it and break every later
//! node creation of the run (worker respawns, Python attaches).
//!
//! So the supervisor creates that segment itself, before any iceoryx2 node of the run exists:
//! exclusively (a name someone else took first is refused, never used), mode 0200 while it
//! writes the contents iceoryx2 expects, then 0600; iceoryx2 then only ever opens it. No window
//! exists in which another user could open it. Workers only check it
//! ([`check_global_segment`]). The supervisor checks all of the run's files once its services and
//! its spawned workers' ports exist ([`check_run_files`]): a file of another user, or one open to
//! group or others, is refused with its name.
//!
//! Every other name iceoryx2 uses holds a port id (a time in nanoseconds, a pid and a counter),
//! so nobody can know it in advance, and iceoryx2 creates it exclusively, except a connection
//! between two ports, which either end may create or open (iceoryx2-cal
//! `zero_copy_connection/common.rs`, `create_or_open_shm`). Its name is known once both ports'
//! ids are, and a new publisher's id shows in the name of its data segment, created an instant
//! before its connections. Another user who won that race would own the connection. So each
//! worker, once its ports exist and before it says hello, checks every file of the run it has
//! mapped ([`check_mapped_files`]): only this user's may be. Files of another user that nobody
//! maps are harmless: iceoryx2 never opens a name it did not create first, and /dev/shm's sticky
//! bit keeps anybody but their owner from replacing this user's files.

use std::io::Write;
use std::os::unix::fs::{MetadataExt, OpenOptionsExt, PermissionsExt};
use std::path::{Path, PathBuf};

/// Where iceoryx2 (POSIX shared memory, on Linux) puts a run's segments.
pub const SHM_DIR: &str = "/dev/shm";

/// The iceoryx2 version in the segment names (`.<major>_<minor>_<patch>`), pinned with the crate.
const ICEORYX2_VERSION: (u64, u64, u64) = (0, 10, 0);

/// SHA-1 (hex) of the Rust type name of the segment's contents,
/// `iceoryx2::node::global_management_segment::State`, which iceoryx2 puts into the names of its
/// dynamic storages (iceoryx2-cal `dynamic_storage_configuration.rs`, `path_for_with_type`).
const GLOBAL_MGMT_TYPE_HASH: &str = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";

/// The global management segment of run `run_id`, as iceoryx2 names it:
/// `<prefix><type hash>_node.<version>.global_mgmt` (iceoryx2
/// `GlobalManagementSegment::dynamic_storage_config`). A test checks that iceoryx2 agrees.
pub fn global_segment(run_id: &str) -> PathBuf {
    let (major, minor, patch) = ICEORYX2_VERSION;
    let prefix = crate::shm_prefix(run_id);
    Path::new(SHM_DIR).join(format!("{prefix}{GLOBAL_MGMT_TYPE_HASH}_node.{major}_{minor}_{patch}.global_mgmt"))
}

/// The bytes iceoryx2 0.10.0 writes into a new global management segment: its
/// `dynamic_storage::posix_shared_memory::Data<State>`, `#[repr(C)]`: the package version
/// (`major << 32 | minor << 16 | patch`, nonzero = initialised), then the node counter (u32,
/// starting at 0) and padding to 8 bytes.
fn global_segment_contents() -> [u8; 16] {
    let (major, minor, patch) = ICEORYX2_VERSION;
    let mut b = [0u8; 16];
    b[..8].copy_from_slice(&(major << 32 | minor << 16 | patch).to_ne_bytes());
    b
}

/// Create run `run_id`'s global management segment privately (see the module): owner-only from
/// the moment it exists, by this process. A name that exists already is refused with what is
/// known about it, whoever made it: a run id is fresh, so the file is someone else's attempt.
pub fn create_global_segment(run_id: &str) -> Result<PathBuf, String> {
    let path = global_segment(run_id);
    let mut f = match std::fs::OpenOptions::new()
        .write(true)
        .create_new(true) // O_CREAT | O_EXCL: never opens an existing file, nor follows a symlink
        .mode(0o200)
        .open(&path)
    {
        Ok(f) => f,
        Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
            let who = std::fs::symlink_metadata(&path)
                .map(|m| format!(" (uid {}, mode {:04o})", m.uid(), m.mode() & 0o7777))
                .unwrap_or_default();
            return Err(format!(
                "{} exists already{who}: another process took this run's shared-memory name first; \
                 refusing to use it",
                path.display()
            ));
        }
        Err(e) => return Err(format!("cannot create {}: {e}", path.display())),
    };
    let written = f
        .write_all(&global_segment_contents())
        .and_then(|()| f.set_permissions(std::fs::Permissions::from_mode(0o600)))
        .and_then(|()| f.metadata());
    match written {
        Ok(m) if m.mode() & 0o7777 == 0o600 && m.uid() == nix::unistd::geteuid().as_raw() => Ok(path),
        Ok(m) => {
            let _ = std::fs::remove_file(&path);
            Err(format!(
                "{} came out with mode {:04o}, uid {}: refusing it",
                path.display(),
                m.mode() & 0o7777,
                m.uid()
            ))
        }
        Err(e) => {
            let _ = std::fs::remove_file(&path);
            Err(format!("cannot initialise {}: {e}", path.display()))
        }
    }
}

/// Why file `path` (of a run's shared memory) must not be used, if it must not: it is not a
/// regular file, belongs to another user, or is open to group or others.
fn file_problem(path: &Path, meta: &std::fs::Metadata) -> Option<String> {
    let me = nix::unistd::geteuid().as_raw();
    let mode = meta.mode() & 0o7777;
    if !meta.file_type().is_file() {
        Some(format!("{} is not a regular file: refusing a run whose shared memory someone replaced", path.display()))
    } else if meta.uid() != me {
        Some(format!(
            "{} belongs to uid {}, not to this run's user (uid {me}): another user put a file among this \
             run's shared memory; refusing to use the run",
            path.display(),
            meta.uid()
        ))
    } else if mode & 0o077 != 0 {
        Some(format!(
            "{} has mode {mode:04o}: other users could write this run's shared memory; refusing to use the run",
            path.display()
        ))
    } else {
        None
    }
}

/// Check run `run_id`'s global management segment before creating a node in the run: it must
/// exist (the supervisor made it before anything else; iceoryx2 would otherwise create one
/// open to everybody), be a regular file of this user, and be closed to group and others.
pub fn check_global_segment(run_id: &str) -> Result<(), String> {
    let path = global_segment(run_id);
    match std::fs::symlink_metadata(&path) {
        Ok(m) => file_problem(&path, &m).map_or(Ok(()), Err),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Err(format!(
            "{} is missing: the run's supervisor is not running (it creates that file before anything else)",
            path.display()
        )),
        Err(e) => Err(format!("cannot inspect {}: {e}", path.display())),
    }
}

/// Check every file of run `run_id` in [`SHM_DIR`]: each must be a regular file of this user,
/// closed to group and others. Returns how many there are; the first that is not is refused with
/// its name. Files that vanish while this looks are skipped.
pub fn check_run_files(run_id: &str) -> Result<usize, String> {
    let prefix = crate::shm_prefix(run_id);
    let entries = std::fs::read_dir(SHM_DIR).map_err(|e| format!("cannot list {SHM_DIR}: {e}"))?;
    let mut n = 0;
    for e in entries.flatten() {
        if !e.file_name().to_string_lossy().starts_with(&prefix) {
            continue;
        }
        let path = e.path();
        match std::fs::symlink_metadata(&path) {
            Ok(m) => {
                if let Some(why) = file_problem(&path, &m) {
                    return Err(why);
                }
                n += 1;
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(e) => return Err(format!("cannot inspect {}: {e}", path.display())),
        }
    }
    Ok(n)
}

/// The shared memory run `run_id`'s files in [`SHM_DIR`] reserve, and how much of it is not
/// backed by memory yet, in bytes. iceoryx2 sizes a segment for every sample it may hold and
/// the kernel backs its pages only as they are first written, so a /dev/shm too small for the
/// run is not seen when the segments are made but when a message fills a page past the end: the
/// process writing it dies of SIGBUS. Files that vanish while this looks are skipped.
pub fn run_files_bytes(run_id: &str) -> Result<(u64, u64), String> {
    let prefix = crate::shm_prefix(run_id);
    let entries = std::fs::read_dir(SHM_DIR).map_err(|e| format!("cannot list {SHM_DIR}: {e}"))?;
    let (mut reserved, mut unbacked) = (0u64, 0u64);
    for e in entries.flatten() {
        if !e.file_name().to_string_lossy().starts_with(&prefix) {
            continue;
        }
        match std::fs::symlink_metadata(e.path()) {
            Ok(m) => {
                reserved += m.size();
                unbacked += m.size().saturating_sub(m.blocks() * 512);
            }
            Err(e) if e.kind() == std::io::ErrorKind::NotFound => {}
            Err(err) => return Err(format!("cannot inspect {}: {err}", e.path().display())),
        }
    }
    Ok((reserved, unbacked))
}

/// Bytes free in [`SHM_DIR`] for this user.
pub fn free_bytes() -> Result<u64, String> {
    let st =
        nix::sys::statvfs::statvfs(SHM_DIR).map_err(|e| format!("cannot read the free space of {SHM_DIR}: {e}"))?;
    Ok(st.blocks_available() as u64 * st.fragment_size() as u64)
}

/// Check every file of run `run_id` this process has mapped (`/proc/self/maps`): each must still
/// be at its name (same inode), and be this user's, closed to group and others. A mapped file
/// that was deleted since is refused too: who owns it cannot be told any more. Returns how many
/// were checked.
pub fn check_mapped_files(run_id: &str) -> Result<usize, String> {
    let maps = std::fs::read_to_string("/proc/self/maps").map_err(|e| format!("cannot read /proc/self/maps: {e}"))?;
    let run_files = format!("{SHM_DIR}/{}", crate::shm_prefix(run_id));
    let mut seen = std::collections::BTreeSet::new();
    for line in maps.lines() {
        // address perms offset dev inode pathname
        let mut f = line.splitn(6, ' ');
        let (Some(inode), Some(path)) = (f.nth(4), f.next()) else { continue };
        let path = path.trim_start();
        if !path.starts_with(&run_files) || !seen.insert(path.to_string()) {
            continue;
        }
        if let Some(name) = path.strip_suffix(" (deleted)") {
            return Err(format!(
                "{name} is mapped by this process but was deleted, so who owns it cannot be told; \
                 refusing to work with it"
            ));
        }
        let meta = std::fs::symlink_metadata(path).map_err(|e| format!("cannot inspect {path}: {e}"))?;
        if inode.parse::<u64>().ok() != Some(meta.ino()) {
            return Err(format!("{path} was replaced while this process had it mapped; refusing to work with it"));
        }
        if let Some(why) = file_problem(Path::new(path), &meta) {
            return Err(why);
        }
    }
    Ok(seen.len())
}

#[cfg(test)]
mod tests {
    use super::*;
    use iceoryx2::prelude::*;

    /// A config of its own for one test (prefix and root), so tests never meet.
    fn isolated(tag: &str) -> (String, Config) {
        let run_id = format!("t{tag}{:x}", std::process::id());
        let mut cfg = Config::default();
        cfg.global.prefix = FileName::new(crate::shm_prefix(&run_id).as_bytes()).unwrap();
        let root = std::env::temp_dir().join(format!("hdca-proto-shm-{run_id}/"));
        std::fs::create_dir_all(&root).unwrap();
        let root = format!("{}/", root.display());
        cfg.global.set_root_path(&iceoryx2::prelude::Path::new(root.as_bytes()).unwrap());
        (run_id, cfg)
    }

    fn cleanup(run_id: &str, cfg: &Config) {
        for e in std::fs::read_dir(SHM_DIR).unwrap().flatten() {
            if e.file_name().to_string_lossy().starts_with(&crate::shm_prefix(run_id)) {
                let _ = std::fs::remove_file(e.path());
            }
        }
        let _ = std::fs::remove_dir_all(cfg.global.root_path().to_string());
    }

    fn mode(p: &std::path::Path) -> u32 {
        std::fs::metadata(p).unwrap().mode() & 0o7777
    }

    /// What iceoryx2 does on its own: the segment this module exists for comes out world-writable
    /// (if a new iceoryx2 stops doing that, this test says so).
    #[test]
    fn iceoryx2_alone_makes_the_global_segment_world_writable() {
        let (run_id, cfg) = isolated("alone");
        let node = NodeBuilder::new().config(&cfg).create::<ipc::Service>().unwrap();
        let seg = global_segment(&run_id);
        assert!(seg.exists(), "iceoryx2 names its segment otherwise than {}", seg.display());
        assert_eq!(mode(&seg), 0o666);
        assert!(check_run_files(&run_id).unwrap_err().contains(&seg.display().to_string()));
        drop(node);
        cleanup(&run_id, &cfg);
    }

    /// The segment made here is what iceoryx2 expects: nodes open it (their ids draw on its
    /// counter), it stays 0600, and services and ports add only private files.
    #[test]
    fn a_precreated_global_segment_is_used_by_iceoryx2_and_stays_private() {
        let (run_id, cfg) = isolated("pre");
        let seg = create_global_segment(&run_id).unwrap();
        assert_eq!(mode(&seg), 0o600);
        check_global_segment(&run_id).unwrap();
        let a = NodeBuilder::new().config(&cfg).create::<ipc::Service>().unwrap();
        let b = NodeBuilder::new().config(&cfg).create::<ipc::Service>().unwrap();
        assert_ne!(a.id(), b.id());
        let counter = u32::from_ne_bytes(std::fs::read(&seg).unwrap()[8..12].try_into().unwrap());
        assert_eq!(counter, 2, "iceoryx2 did not draw its node ids from our segment");
        let name = ServiceName::new("hdca/test").unwrap();
        let svc = a.service_builder(&name).publish_subscribe::<[u64]>().create().unwrap();
        let publisher = svc.publisher_builder().initial_max_slice_len(8).create().unwrap();
        let svc_b = b.service_builder(&name).publish_subscribe::<[u64]>().open().unwrap();
        let sub = svc_b.subscriber_builder().create().unwrap();
        let ev = a.service_builder(&name).event().create().unwrap();
        let _notifier = ev.notifier_builder().create().unwrap();
        assert_eq!(mode(&seg), 0o600);
        let n = check_run_files(&run_id).unwrap();
        assert!(n >= 4, "only {n} files");
        let mapped = check_mapped_files(&run_id).unwrap();
        assert!(mapped >= 3, "only {mapped} mapped files");
        // A second creation (a squatter's name, or a stale one) is refused with the name.
        assert!(create_global_segment(&run_id).unwrap_err().contains(&seg.display().to_string()));
        drop((sub, publisher, svc, svc_b, ev, a, b));
        cleanup(&run_id, &cfg);
    }

    #[test]
    fn a_missing_or_open_segment_is_refused_with_its_name() {
        let (run_id, cfg) = isolated("chk");
        let seg = global_segment(&run_id);
        assert!(check_global_segment(&run_id).unwrap_err().contains("missing"));
        create_global_segment(&run_id).unwrap();
        std::fs::set_permissions(&seg, std::fs::Permissions::from_mode(0o660)).unwrap();
        let e = check_global_segment(&run_id).unwrap_err();
        assert!(e.contains(&seg.display().to_string()) && e.contains("0660"), "{e}");
        assert!(check_run_files(&run_id).unwrap_err().contains("0660"));
        std::fs::set_permissions(&seg, std::fs::Permissions::from_mode(0o600)).unwrap();
        assert_eq!(check_run_files(&run_id), Ok(1));
        // A file someone else put among the run's names (only root can make one here).
        let squat = std::path::Path::new(SHM_DIR).join(format!("{}squat", crate::shm_prefix(&run_id)));
        std::fs::write(&squat, b"").unwrap();
        std::fs::set_permissions(&squat, std::fs::Permissions::from_mode(0o600)).unwrap();
        if nix::unistd::chown(&squat, Some(nix::unistd::Uid::from_raw(65534)), None).is_ok() {
            let e = check_run_files(&run_id).unwrap_err();
            assert!(e.contains(&squat.display().to_string()) && e.contains("uid 65534"), "{e}");
        } else {
            eprintln!("skipping the other-owner case: not root, cannot give a file away");
        }
        cleanup(&run_id, &cfg);
    }
}
