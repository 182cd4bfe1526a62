//! Checks a command makes before it does any work: that every file it will write can be written
//! where the user asked, and that a file it reads is no larger than the command can mean.
//!
//! A command that writes two files checks both paths first, so a mistake in the second never
//! leaves the first written; errors name the user's path, never a temporary one. This module
//! owns no file format and writes nothing.
use std::io;
use std::path::Path;

/// Whether `path` can become an output file: it names a file (not `.`, `..` or a directory) in
/// a folder that exists. The error is the one a write would meet, with the reason spelled out.
pub fn output_path(path: &Path) -> io::Result<()> {
    if path.file_name().is_none() {
        return Err(io::Error::new(
            io::ErrorKind::InvalidInput,
            format!("{} names no file", path.display()),
        ));
    }
    if path.is_dir() {
        return Err(io::Error::new(
            io::ErrorKind::IsADirectory,
            format!("{} is a directory, not a file", path.display()),
        ));
    }
    let dir = match path.parent() {
        Some(dir) if !dir.as_os_str().is_empty() => dir,
        _ => Path::new("."),
    };
    if !dir.is_dir() {
        return Err(io::Error::new(
            io::ErrorKind::NotFound,
            format!(
                "cannot write {}: the folder {} does not exist",
                path.display(),
                dir.display()
            ),
        ));
    }
    Ok(())
}

pub use bex_core::export::read_bounded;

/// [`read_bounded`] for text: the file must also be UTF-8.
pub fn read_text_bounded(path: &Path, limit: u64) -> io::Result<String> {
    String::from_utf8(read_bounded(path, limit)?)
        .map_err(|_| io::Error::new(io::ErrorKind::InvalidData, "not UTF-8 text"))
}

/// The largest text input bex reads whole (config, state, actions, calibration files): far above
/// any real one, far below the memory of any machine that trains.
pub const MAX_TEXT_INPUT: u64 = 256 << 20;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_directory_is_not_an_output_and_not_text() {
        assert!(output_path(Path::new("/tmp")).is_err());
        let err = read_text_bounded(Path::new("/"), 1024).unwrap_err();
        assert!(err.to_string().contains("directory"), "{err}");
    }

    #[test]
    fn an_output_in_a_missing_folder_names_the_users_path() {
        let err = output_path(Path::new("no-such-folder-bex/r.json")).unwrap_err();
        assert!(
            err.to_string().contains("no-such-folder-bex/r.json"),
            "{err}"
        );
        output_path(Path::new("r.json")).unwrap();
    }
}
