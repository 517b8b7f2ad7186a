//! The file operations the report buffer does after opening, behind a trait so that tests
//! can inject a full disk, a failing write or a probe of which thread does I/O.
//!
//! [`RealFs`] is the default (the OS file system). Reading a directory back at open time
//! uses `std::fs` directly: it happens once, before any report is made.

use std::fmt::Debug;
use std::fs::{File, OpenOptions};
use std::io::{self, Write};
use std::path::Path;
use std::sync::Arc;

/// An open segment file, appended to by the processing thread and fsynced by the storage
/// thread at the same time (hence `&self`).
pub trait SegmentFile: Send + Sync + Debug {
    /// Appends some of `buf` at the end of the file (like `write(2)` on an `O_APPEND` fd).
    fn append(&self, buf: &[u8]) -> io::Result<usize>;
    /// Cuts the file to `len` bytes (to undo a partial append).
    fn set_len(&self, len: u64) -> io::Result<()>;
    /// Makes the file's data durable (`fdatasync`).
    fn sync_data(&self) -> io::Result<()>;
    /// The file's length now.
    fn size(&self) -> io::Result<u64>;
}

/// The file system the buffer writes to.
pub trait StorageFs: Send + Sync + Debug {
    /// Opens `path` for appending, creating it if missing.
    fn open_append(&self, path: &Path) -> io::Result<Arc<dyn SegmentFile>>;
    /// Deletes a file.
    fn remove(&self, path: &Path) -> io::Result<()>;
    /// Creates or truncates `path`, writes `bytes` and fsyncs it.
    fn write_synced(&self, path: &Path, bytes: &[u8]) -> io::Result<()>;
    /// Renames `from` over `to`.
    fn rename(&self, from: &Path, to: &Path) -> io::Result<()>;
    /// Fsyncs a directory (makes creations, deletions and renames in it durable).
    fn sync_dir(&self, dir: &Path) -> io::Result<()>;
}

/// The OS file system.
#[derive(Debug, Clone, Copy, Default)]
pub struct RealFs;

#[derive(Debug)]
struct RealSegmentFile(File);

impl SegmentFile for RealSegmentFile {
    fn append(&self, buf: &[u8]) -> io::Result<usize> {
        (&self.0).write(buf)
    }

    fn set_len(&self, len: u64) -> io::Result<()> {
        self.0.set_len(len)
    }

    fn sync_data(&self) -> io::Result<()> {
        self.0.sync_data()
    }

    fn size(&self) -> io::Result<u64> {
        Ok(self.0.metadata()?.len())
    }
}

impl StorageFs for RealFs {
    fn open_append(&self, path: &Path) -> io::Result<Arc<dyn SegmentFile>> {
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        Ok(Arc::new(RealSegmentFile(file)))
    }

    fn remove(&self, path: &Path) -> io::Result<()> {
        std::fs::remove_file(path)
    }

    fn write_synced(&self, path: &Path, bytes: &[u8]) -> io::Result<()> {
        let mut file = File::create(path)?;
        file.write_all(bytes)?;
        file.sync_data()
    }

    fn rename(&self, from: &Path, to: &Path) -> io::Result<()> {
        std::fs::rename(from, to)
    }

    fn sync_dir(&self, dir: &Path) -> io::Result<()> {
        File::open(dir)?.sync_all()
    }
}

/// Whether an error means the medium is full (no space, or over quota).
pub(super) fn is_disk_full(e: &io::Error) -> bool {
    // ENOSPC = 28, EDQUOT = 122 on Linux.
    matches!(
        e.kind(),
        io::ErrorKind::StorageFull | io::ErrorKind::QuotaExceeded
    ) || matches!(e.raw_os_error(), Some(28) | Some(122))
}
