//! Reading a whole input file with a bound: the one way bex and firmware-sim read a file a user
//! names (weights files, float policies, configs, action and calibration files).
//!
//! A directory, a device that never ends (`/dev/zero`) or a file larger than the bound is refused
//! after at most `limit + 1` bytes, so no input can make a tool read until memory runs out. The
//! errors say why, not which file: the caller names its input.

use std::format;
use std::fs::File;
use std::io::{self, Read};
use std::path::Path;
use std::vec::Vec;

/// Reads all of `path`, refusing more than `limit` bytes (see the module doc).
pub fn read_bounded(path: &Path, limit: u64) -> io::Result<Vec<u8>> {
    let file = File::open(path)?;
    let meta = file.metadata()?;
    if meta.is_dir() {
        return Err(io::Error::new(
            io::ErrorKind::IsADirectory,
            "is a directory, not a file",
        ));
    }
    if meta.len() > limit {
        return Err(io::Error::new(
            io::ErrorKind::FileTooLarge,
            format!("{} bytes is more than the limit of {limit}", meta.len()),
        ));
    }
    let mut bytes = Vec::new();
    file.take(limit.saturating_add(1)).read_to_end(&mut bytes)?;
    if bytes.len() as u64 > limit {
        return Err(io::Error::new(
            io::ErrorKind::FileTooLarge,
            format!("more than the limit of {limit} bytes"),
        ));
    }
    Ok(bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_device_that_never_ends_is_refused_at_the_limit() {
        let err = read_bounded(Path::new("/dev/zero"), 1024).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::FileTooLarge, "{err}");
        assert!(std::format!("{err}").contains("1024"), "{err}");
    }

    #[test]
    fn a_directory_is_not_an_input() {
        let err = read_bounded(Path::new("/"), 1024).unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::IsADirectory, "{err}");
    }

    #[test]
    fn a_file_within_the_limit_is_read_whole() {
        let path = std::env::temp_dir().join(std::format!("bex-bounded-{}", std::process::id()));
        std::fs::write(&path, b"0123456789").unwrap();
        assert_eq!(read_bounded(&path, 10).unwrap(), b"0123456789");
        assert!(read_bounded(&path, 9).is_err());
        std::fs::remove_file(&path).unwrap();
    }
}
