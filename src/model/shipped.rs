//! The models the repository ships, and which one runs when the user names
//! none: `process` and `eval` pick the same way, so eval's rows score what
//! `process` writes.

use std::path::PathBuf;

use super::CONFIG_FILE;

/// The shipped model directories (`models/` of the source tree).
fn shipped_models_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("models")
}

/// The default model, trained with metadata dropout (best with the rig calibration).
pub fn default_model_dir() -> PathBuf {
    shipped_models_dir().join("default")
}

/// The model specialised for runs without metadata (`models/metadata-free/README.md`).
fn metadata_free_model_dir() -> PathBuf {
    shipped_models_dir().join("metadata-free")
}

/// The shipped model for a run: the metadata-free one when the model gets no
/// metadata and that model is present (without metadata it is much better:
/// Unstr and rig discovery in its card), else the default.
pub fn shipped_model_dir(without_metadata: bool) -> PathBuf {
    let metadata_free = metadata_free_model_dir();
    if without_metadata && metadata_free.join(CONFIG_FILE).exists() {
        metadata_free
    } else {
        default_model_dir()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn runs_without_metadata_get_the_metadata_free_model_and_others_the_default() {
        assert_eq!(shipped_model_dir(false), default_model_dir());
        assert_eq!(shipped_model_dir(true), metadata_free_model_dir());
        assert!(default_model_dir().join(CONFIG_FILE).exists());
    }
}
