//! Named `f32` tensors in a safetensors file, written atomically.
//!
//! Used for model weights and training checkpoints. Writing goes to a
//! temporary file in the same directory, is flushed, then renamed over the
//! target, so a crash never leaves a half-written file under the real name.
//! Reading validates the header against the file length (a truncated file is
//! an error, not a panic) and accepts only f32 tensors.

use std::collections::{BTreeMap, HashMap};
use std::io::Write;
use std::path::Path;

use safetensors::{Dtype, SafeTensors, tensor::TensorView};

/// One tensor: shape and row-major values.
#[derive(Debug, Clone, PartialEq)]
pub struct NamedTensor {
    /// Shape.
    pub shape: Vec<usize>,
    /// Values, row-major.
    pub values: Vec<f32>,
}

/// Errors reading or writing tensor files.
#[derive(Debug, thiserror::Error)]
pub enum TensorFileError {
    /// The file could not be read or written.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The I/O error.
        source: std::io::Error,
    },
    /// The bytes are not a valid safetensors file (truncated, corrupt header...).
    #[error("{path}: not a valid safetensors file ({reason})")]
    Corrupt {
        /// The file.
        path: String,
        /// What the parser said.
        reason: String,
    },
    /// A tensor is not f32.
    #[error("{path}: tensor '{name}' has dtype {dtype}, expected F32")]
    WrongDtype {
        /// The file.
        path: String,
        /// Tensor name.
        name: String,
        /// Its dtype.
        dtype: String,
    },
    /// A tensor's byte length does not match its shape.
    #[error("tensor '{name}' has {got} values but shape {shape:?}")]
    BadShape {
        /// Tensor name.
        name: String,
        /// Value count.
        got: usize,
        /// Declared shape.
        shape: Vec<usize>,
    },
}

fn io_error(path: &Path) -> impl FnOnce(std::io::Error) -> TensorFileError + '_ {
    move |source| TensorFileError::Io { path: path.display().to_string(), source }
}

/// Writes `tensors` and string `metadata` to `path` atomically.
pub fn write(
    path: &Path,
    tensors: &BTreeMap<String, NamedTensor>,
    metadata: HashMap<String, String>,
) -> Result<(), TensorFileError> {
    let mut bytes: Vec<(String, Vec<u8>, Vec<usize>)> = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let n: usize = t.shape.iter().product();
        if n != t.values.len() {
            return Err(TensorFileError::BadShape { name: name.clone(), got: t.values.len(), shape: t.shape.clone() });
        }
        bytes.push((name.clone(), t.values.iter().flat_map(|v| v.to_le_bytes()).collect(), t.shape.clone()));
    }
    let views = bytes
        .iter()
        .map(|(name, data, shape)| Ok((name.as_str(), TensorView::new(Dtype::F32, shape.clone(), data)?)))
        .collect::<Result<Vec<_>, safetensors::SafeTensorError>>()
        .map_err(|e| TensorFileError::Corrupt { path: path.display().to_string(), reason: e.to_string() })?;
    let serialised = safetensors::tensor::serialize(views, Some(metadata))
        .map_err(|e| TensorFileError::Corrupt { path: path.display().to_string(), reason: e.to_string() })?;
    write_atomically(path, &serialised)
}

/// Writes `bytes` to `path` through a temporary file and a rename.
pub fn write_atomically(path: &Path, bytes: &[u8]) -> Result<(), TensorFileError> {
    let dir = path.parent().filter(|p| !p.as_os_str().is_empty()).unwrap_or(Path::new("."));
    std::fs::create_dir_all(dir).map_err(io_error(dir))?;
    let file_name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "file".into());
    let tmp = dir.join(format!(".{file_name}.{}.tmp", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp).map_err(io_error(&tmp))?;
        f.write_all(bytes).map_err(io_error(&tmp))?;
        f.sync_all().map_err(io_error(&tmp))?;
    }
    std::fs::rename(&tmp, path).map_err(io_error(path))
}

/// Tensors and metadata read back from a file.
#[derive(Debug, Clone, Default)]
pub struct TensorFile {
    /// Tensors by name.
    pub tensors: BTreeMap<String, NamedTensor>,
    /// String metadata of the header.
    pub metadata: HashMap<String, String>,
}

/// Parses safetensors bytes (all tensors must be f32).
pub fn parse(path_for_messages: &Path, bytes: &[u8]) -> Result<TensorFile, TensorFileError> {
    let shown = path_for_messages.display().to_string();
    let corrupt =
        |e: safetensors::SafeTensorError| TensorFileError::Corrupt { path: shown.clone(), reason: e.to_string() };
    let (_, meta) = SafeTensors::read_metadata(bytes).map_err(corrupt)?;
    let metadata = meta.metadata().clone().unwrap_or_default();
    let parsed = SafeTensors::deserialize(bytes).map_err(corrupt)?;
    let mut tensors = BTreeMap::new();
    for (name, view) in parsed.tensors() {
        if view.dtype() != Dtype::F32 {
            return Err(TensorFileError::WrongDtype {
                path: shown.clone(),
                name,
                dtype: format!("{:?}", view.dtype()),
            });
        }
        let values: Vec<f32> =
            view.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        tensors.insert(name, NamedTensor { shape: view.shape().to_vec(), values });
    }
    Ok(TensorFile { tensors, metadata })
}

/// Reads and parses a file.
pub fn read(path: &Path) -> Result<TensorFile, TensorFileError> {
    let bytes = std::fs::read(path).map_err(io_error(path))?;
    parse(path, &bytes)
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample() -> BTreeMap<String, NamedTensor> {
        let mut m = BTreeMap::new();
        m.insert("a.weight".into(), NamedTensor { shape: vec![2, 3], values: vec![1.0, 2.0, 3.0, 4.0, 5.0, 6.5] });
        m.insert("a.bias".into(), NamedTensor { shape: vec![2], values: vec![-1.0, 0.25] });
        m
    }

    fn temp_dir(name: &str) -> std::path::PathBuf {
        let d = std::env::temp_dir().join(format!("gantrack-tf-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    #[test]
    fn round_trips_values_and_metadata() {
        let dir = temp_dir("rt");
        let path = dir.join("x.safetensors");
        let meta = HashMap::from([("k".to_string(), "v".to_string())]);
        write(&path, &sample(), meta).unwrap();
        let back = read(&path).unwrap();
        assert_eq!(back.tensors, sample());
        assert_eq!(back.metadata.get("k").map(String::as_str), Some("v"));
        // No temporary file is left behind.
        assert_eq!(std::fs::read_dir(&dir).unwrap().count(), 1);
    }

    #[test]
    fn truncated_and_garbage_files_are_errors() {
        let dir = temp_dir("bad");
        let path = dir.join("x.safetensors");
        write(&path, &sample(), HashMap::new()).unwrap();
        let bytes = std::fs::read(&path).unwrap();
        for cut in [0, 4, 8, 20, bytes.len() - 1] {
            assert!(parse(&path, &bytes[..cut]).is_err(), "cut at {cut} parsed");
        }
        assert!(parse(&path, b"not a tensor file at all, really not").is_err());
        assert!(matches!(read(&dir.join("missing")), Err(TensorFileError::Io { .. })));
    }

    #[test]
    fn shape_mismatch_is_rejected_on_write() {
        let mut m = sample();
        m.insert("bad".into(), NamedTensor { shape: vec![3], values: vec![1.0] });
        assert!(matches!(
            write(&temp_dir("shape").join("x"), &m, HashMap::new()),
            Err(TensorFileError::BadShape { .. })
        ));
    }
}
