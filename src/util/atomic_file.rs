//! Outputs are written to a temporary file beside the destination and
//! renamed into place only when complete, so a crash never leaves a
//! half-written file under the real name and the input is never touched.
//! After [`remove_partials_on_interrupt`], Ctrl-C (or SIGTERM) removes the
//! temporary files too.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicPtr, Ordering};

/// A file being written; `commit` renames it into place, dropping without commit removes it.
pub struct AtomicFile {
    temporary: PathBuf,
    destination: PathBuf,
    committed: bool,
    /// Its entry in [`PARTIALS`], when there was a free one.
    slot: Option<usize>,
}

/// The temporary files being written now, as C strings, for the signal handler: `unlink` is
/// async-signal-safe, and the handler neither allocates nor locks. Entries are leaked, never
/// freed, so a handler running on another thread never reads freed memory.
static PARTIALS: [AtomicPtr<libc::c_char>; 16] =
    [const { AtomicPtr::new(std::ptr::null_mut()) }; 16];

fn register(path: &Path) -> Option<usize> {
    use std::os::unix::ffi::OsStrExt;
    let raw = std::ffi::CString::new(path.as_os_str().as_bytes())
        .ok()?
        .into_raw();
    let slot = PARTIALS.iter().position(|entry| {
        entry
            .compare_exchange(
                std::ptr::null_mut(),
                raw,
                Ordering::SeqCst,
                Ordering::SeqCst,
            )
            .is_ok()
    });
    if slot.is_none() {
        // SAFETY: `raw` came from `into_raw` above and was stored nowhere.
        drop(unsafe { std::ffi::CString::from_raw(raw) });
    }
    slot
}

fn unregister(slot: Option<usize>) {
    if let Some(slot) = slot {
        PARTIALS[slot].store(std::ptr::null_mut(), Ordering::SeqCst);
    }
}

extern "C" fn remove_partials_and_exit(signal: libc::c_int) {
    for entry in &PARTIALS {
        let raw = entry.load(Ordering::SeqCst);
        if !raw.is_null() {
            // SAFETY: a NUL-terminated string that is never freed.
            unsafe { libc::unlink(raw) };
        }
    }
    // SAFETY: _exit is async-signal-safe; the shell's convention for a death by signal.
    unsafe { libc::_exit(128 + signal) };
}

/// Makes SIGINT and SIGTERM remove every temporary file still being written, then exit
/// with 128 + the signal: an interrupted run leaves neither a result nor a hidden partial.
pub fn remove_partials_on_interrupt() {
    let handler = remove_partials_and_exit as extern "C" fn(libc::c_int) as libc::sighandler_t;
    for signal in [libc::SIGINT, libc::SIGTERM] {
        // SAFETY: installs a handler that only calls async-signal-safe functions.
        unsafe { libc::signal(signal, handler) };
    }
}

impl AtomicFile {
    /// Reserve a temporary path beside `destination` for a writer that opens files by path.
    /// Refuses when `destination` is one of `inputs`.
    pub fn reserve(destination: &Path, inputs: &[&Path]) -> std::io::Result<AtomicFile> {
        for input in inputs {
            if same_file(destination, input) {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    format!(
                        "output {} is the input file; refusing to overwrite it",
                        destination.display()
                    ),
                ));
            }
        }
        // Refused now: the rename at the end would fail only after all the work.
        if destination.is_dir() {
            return Err(std::io::Error::new(
                std::io::ErrorKind::InvalidInput,
                format!(
                    "output {} is a directory; name a file",
                    destination.display()
                ),
            ));
        }
        let dir = destination
            .parent()
            .filter(|p| !p.as_os_str().is_empty())
            .unwrap_or(Path::new("."));
        let name = destination
            .file_name()
            .map(|n| n.to_string_lossy().to_string())
            .unwrap_or_else(|| "out".into());
        let temporary = dir.join(format!(".{name}.{}.partial", std::process::id()));
        let slot = register(&temporary);
        Ok(AtomicFile {
            temporary,
            destination: destination.to_path_buf(),
            committed: false,
            slot,
        })
    }

    /// Create the temporary file. Refuses when `destination` is one of `inputs`.
    pub fn create(
        destination: &Path,
        inputs: &[&Path],
    ) -> std::io::Result<(AtomicFile, BufWriter<File>)> {
        let atomic = AtomicFile::reserve(destination, inputs)?;
        let file = File::create(&atomic.temporary).map_err(|e| {
            std::io::Error::new(
                e.kind(),
                format!("cannot create {}: {e}", atomic.temporary.display()),
            )
        })?;
        Ok((atomic, BufWriter::with_capacity(1 << 20, file)))
    }

    /// Where the content is written until `commit`.
    pub fn temporary_path(&self) -> &Path {
        &self.temporary
    }

    pub fn commit(mut self) -> std::io::Result<()> {
        std::fs::rename(&self.temporary, &self.destination).map_err(|e| {
            std::io::Error::new(
                e.kind(),
                format!(
                    "cannot rename {} to {}: {e}",
                    self.temporary.display(),
                    self.destination.display()
                ),
            )
        })?;
        self.committed = true;
        unregister(self.slot.take());
        Ok(())
    }
}

impl Drop for AtomicFile {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.temporary);
        }
        unregister(self.slot.take());
    }
}

/// Whether two paths name one file, also when neither exists yet (then their
/// directories are resolved: `out.mcap` and `./out.mcap` are one file).
pub fn same_file(a: &Path, b: &Path) -> bool {
    resolved(a) == resolved(b)
}

fn resolved(path: &Path) -> PathBuf {
    if let Ok(full) = path.canonicalize() {
        return full;
    }
    let dir = path
        .parent()
        .filter(|p| !p.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    match (dir.canonicalize(), path.file_name()) {
        (Ok(dir), Some(name)) => dir.join(name),
        _ => path.to_path_buf(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::io::Write;

    #[test]
    fn same_file_resolves_paths_that_do_not_exist_yet() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("out.mcap");
        let b = dir.path().join(".").join("out.mcap");
        assert!(same_file(&a, &b));
        assert!(!same_file(&a, &dir.path().join("report.json")));
        std::fs::write(&a, b"x").unwrap();
        assert!(same_file(&a, &b));
    }

    #[test]
    fn a_directory_is_refused_as_destination() {
        let dir = tempfile::tempdir().unwrap();
        let err = AtomicFile::create(dir.path(), &[]).err().expect("refused");
        assert!(err.to_string().contains("is a directory"), "{err}");
    }

    #[test]
    fn commit_renames_and_drop_cleans_up() {
        let dir = tempfile::tempdir().unwrap();
        let dest = dir.path().join("out.mcap");
        let (file, mut w) = AtomicFile::create(&dest, &[]).unwrap();
        w.write_all(b"x").unwrap();
        drop(w);
        assert!(!dest.exists());
        file.commit().unwrap();
        assert_eq!(std::fs::read(&dest).unwrap(), b"x");
        {
            let (_file, mut w) = AtomicFile::create(&dir.path().join("b"), &[]).unwrap();
            w.write_all(b"y").unwrap();
        }
        assert_eq!(
            std::fs::read_dir(dir.path()).unwrap().count(),
            1,
            "partial file removed"
        );
    }

    #[test]
    fn refuses_to_overwrite_input() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.mcap");
        std::fs::write(&input, b"data").unwrap();
        let err = AtomicFile::create(&dir.path().join("./in.mcap"), &[&input])
            .err()
            .unwrap();
        assert!(err.to_string().contains("is the input file"));
        assert_eq!(std::fs::read(&input).unwrap(), b"data");
    }
}
