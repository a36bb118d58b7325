//! Where the shared, read-only data sets live (NGSIM, ETH/UCY), found
//! without naming any machine's path.
//!
//! The data sits beside the repository: `<repository>/../shared/data/...`.
//! [`shared_data_path`] looks for `shared/data` in the current directory and
//! each of its ancestors (so it is found from the repository root, from a crate
//! directory below it, where `cargo test` runs a crate's tests, and from a git
//! worktree whose parent holds the data), unless `GANTRACK_DATA_DIR` names the
//! data directory itself.
//!
//! Tests that need the data call [`require_or_skip`]: with
//! `GANTRACK_REQUIRE_TOOLS` set (as CI does) missing data fails the test, so CI
//! cannot pass by skipping; without it the test notes the skip.

use std::path::{Path, PathBuf};

/// Environment variable naming the shared data directory (the one holding
/// `ngsim/` and `eth-ucy/`); it overrides the search beside the repository.
pub const DATA_DIR_ENV: &str = "GANTRACK_DATA_DIR";

/// Environment variable that makes tests fail instead of skipping when an
/// external tool or a data set they need is missing (CI sets it).
pub const REQUIRE_ENV: &str = "GANTRACK_REQUIRE_TOOLS";

/// The data directory relative to a directory that holds the repository.
pub const SHARED_DATA_SUBDIR: &str = "shared/data";

/// The path of `relative` (e.g. `ngsim/us101_commonroad_tracks.csv`) in the
/// shared data directory: `$GANTRACK_DATA_DIR/relative` when that variable is
/// set; else `<ancestor>/shared/data/relative` for the nearest ancestor of the
/// current directory where that path exists; else `../shared/data/relative`
/// relative to the current directory (where the repository root expects it),
/// so that an error about the missing file names a sensible place.
pub fn shared_data_path(relative: impl AsRef<Path>) -> PathBuf {
    let relative = relative.as_ref();
    if let Some(dir) = std::env::var_os(DATA_DIR_ENV) {
        return PathBuf::from(dir).join(relative);
    }
    if let Ok(cwd) = std::env::current_dir() {
        for ancestor in cwd.ancestors() {
            let candidate = ancestor.join(SHARED_DATA_SUBDIR).join(relative);
            if candidate.exists() {
                return candidate;
            }
        }
    }
    Path::new("..").join(SHARED_DATA_SUBDIR).join(relative)
}

/// Whether missing tools and data must fail tests (`GANTRACK_REQUIRE_TOOLS` set).
pub fn required() -> bool {
    std::env::var_os(REQUIRE_ENV).is_some()
}

/// For tests: `Some(path)` when `path` exists; otherwise `None` after a note
/// on stderr, so the test can return early. With `GANTRACK_REQUIRE_TOOLS` set
/// a missing path panics instead (the test fails), naming `what` and the path.
///
/// Only tests call this; nothing a request or a command-line argument reaches
/// does.
pub fn require_or_skip(path: &Path, what: &str) -> Option<PathBuf> {
    if path.exists() {
        return Some(path.to_path_buf());
    }
    assert!(
        !required(),
        "missing {what}: {} does not exist and {REQUIRE_ENV} is set (set {DATA_DIR_ENV} to the shared data directory)",
        path.display()
    );
    eprintln!("skipping: {what} not found at {} (set {DATA_DIR_ENV})", path.display());
    None
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_missing_file_falls_back_to_the_repository_sibling_or_the_env_dir() {
        let name = "no-such-data-set/never.csv";
        let path = shared_data_path(name);
        assert!(path.ends_with(Path::new(SHARED_DATA_SUBDIR).join(name)) || path.ends_with(name), "{}", path.display());
        assert!(!path.exists());
    }

    #[test]
    fn an_existing_path_is_available() {
        let here = Path::new(env!("CARGO_MANIFEST_DIR"));
        assert_eq!(require_or_skip(here, "this crate").as_deref(), Some(here));
    }
}
