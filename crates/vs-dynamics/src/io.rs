//! Small safetensors helpers shared by the dataset and model files: little-endian tensor views
//! that borrow the caller's data, atomic writes, and typed reads with errors that name the file,
//! the tensor and the expected vs found shape.

use std::borrow::Cow;
use std::collections::HashMap;
use std::path::{Path, PathBuf};

use safetensors::{Dtype, SafeTensorError, SafeTensors, View};

use crate::error::{DynamicsError, Result};

#[cfg(target_endian = "big")]
compile_error!("vs-dynamics writes safetensors (little-endian) by reinterpreting memory; big-endian hosts are not supported");

/// A tensor to write: dtype, shape and little-endian bytes (borrowed where possible).
pub(crate) struct Tensor<'a> {
    dtype: Dtype,
    shape: Vec<usize>,
    data: Cow<'a, [u8]>,
}

// Some dtypes only data sets and checkpoints write (the `train` feature).
#[cfg_attr(not(feature = "train"), allow(dead_code))]
impl<'a> Tensor<'a> {
    fn of<T: bytemuck::Pod>(dtype: Dtype, shape: Vec<usize>, data: &'a [T]) -> Self {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        Self {
            dtype,
            shape,
            data: Cow::Borrowed(bytemuck::cast_slice(data)),
        }
    }

    pub fn f32(shape: Vec<usize>, data: &'a [f32]) -> Self {
        Self::of(Dtype::F32, shape, data)
    }

    #[cfg(feature = "train")] // only feature data sets store f16
    pub fn f16(shape: Vec<usize>, data: &'a [half::f16]) -> Self {
        Self::of(Dtype::F16, shape, data)
    }

    pub fn u8(shape: Vec<usize>, data: &'a [u8]) -> Self {
        Self::of(Dtype::U8, shape, data)
    }

    pub fn u32(shape: Vec<usize>, data: &'a [u32]) -> Self {
        Self::of(Dtype::U32, shape, data)
    }
}

impl View for Tensor<'_> {
    fn dtype(&self) -> Dtype {
        self.dtype
    }
    fn shape(&self) -> &[usize] {
        &self.shape
    }
    fn data(&self) -> Cow<'_, [u8]> {
        Cow::Borrowed(&self.data)
    }
    fn data_len(&self) -> usize {
        self.data.len()
    }
}

/// Write `tensors` and `metadata` to `path` atomically: safetensors writes a temporary file in
/// the same directory and renames it over `path`, so readers never see a partial file.
pub(crate) fn write(
    path: &Path,
    tensors: Vec<(String, Tensor<'_>)>,
    metadata: HashMap<String, String>,
) -> Result<()> {
    safetensors::serialize_to_file(tensors, Some(metadata), path).map_err(|e| match e {
        SafeTensorError::IoError(source) => DynamicsError::Io {
            path: path.to_path_buf(),
            source,
        },
        source => DynamicsError::Write {
            path: path.to_path_buf(),
            source,
        },
    })
}

/// Write `bytes` to `path` atomically: a sibling temporary file (unique name, created new),
/// flushed to disk, then renamed over `path`. On any failure the temporary file is removed, so
/// neither a partial `path` nor a stray temporary is left behind.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<()> {
    use std::io::Write;
    use std::sync::atomic::{AtomicU64, Ordering};
    static COUNTER: AtomicU64 = AtomicU64::new(0);
    let io_err = |source| DynamicsError::Io {
        path: path.to_path_buf(),
        source,
    };
    let name = path.file_name().ok_or_else(|| {
        io_err(std::io::Error::new(
            std::io::ErrorKind::InvalidInput,
            "not a file path",
        ))
    })?;
    let dir = path
        .parent()
        .filter(|d| !d.as_os_str().is_empty())
        .unwrap_or(Path::new("."));
    let tmp = dir.join(format!(
        ".{}.tmp-{}-{}",
        name.to_string_lossy(),
        std::process::id(),
        COUNTER.fetch_add(1, Ordering::Relaxed)
    ));
    let result = (|| {
        let mut f = std::fs::File::create_new(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
        drop(f);
        std::fs::rename(&tmp, path)
    })();
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result.map_err(io_err)
}

/// The bytes of a file: read whole when small, memory-mapped when large, so that loading a
/// multi-gigabyte feature set costs one copy (into the typed vectors), not two.
pub(crate) enum FileBytes {
    Read(Vec<u8>),
    Mapped(memmap2::Mmap),
}

impl std::ops::Deref for FileBytes {
    type Target = [u8];
    fn deref(&self) -> &[u8] {
        match self {
            FileBytes::Read(v) => v,
            FileBytes::Mapped(m) => m,
        }
    }
}

/// Files above this size are memory-mapped.
const MAP_ABOVE: u64 = 64 << 20;

/// The bytes of a safetensors file. Our writers replace files by rename (never in place), so
/// a mapped file does not change under the reader.
pub(crate) fn read_bytes(path: &Path) -> Result<FileBytes> {
    let io_err = |source| DynamicsError::Io {
        path: path.to_path_buf(),
        source,
    };
    let file = std::fs::File::open(path).map_err(io_err)?;
    let len = file.metadata().map_err(io_err)?.len();
    if len > MAP_ABOVE {
        // SAFETY: the mapping is read-only and our files are only ever replaced by rename.
        let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io_err)?;
        return Ok(FileBytes::Mapped(map));
    }
    let mut v = Vec::with_capacity(len as usize);
    std::io::Read::read_to_end(&mut &file, &mut v).map_err(io_err)?;
    Ok(FileBytes::Read(v))
}

/// Read the safetensors file `path`, check that it is `format` at `version`
/// ([`Reader::expect_format`]), then decode it with `decode`.
pub(crate) fn read_file<T>(
    path: &Path,
    format: &str,
    version: u32,
    decode: impl FnOnce(&Reader<'_>) -> Result<T>,
) -> Result<T> {
    let bytes = read_bytes(path)?;
    let r = Reader::new(path, &bytes)?;
    r.expect_format(format, version)?;
    decode(&r)
}

/// A parsed safetensors file with typed accessors.
pub(crate) struct Reader<'a> {
    pub path: PathBuf,
    st: SafeTensors<'a>,
    pub metadata: HashMap<String, String>,
}

// Some accessors only data sets and checkpoints read (the `train` feature).
#[cfg_attr(not(feature = "train"), allow(dead_code))]
impl<'a> Reader<'a> {
    pub fn new(path: &Path, bytes: &'a [u8]) -> Result<Self> {
        let corrupt = |source| DynamicsError::Corrupt {
            path: path.to_path_buf(),
            source,
        };
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(corrupt)?;
        let st = SafeTensors::deserialize(bytes).map_err(corrupt)?;
        Ok(Self {
            path: path.to_path_buf(),
            st,
            metadata: meta.metadata().clone().unwrap_or_default(),
        })
    }

    /// A required metadata string.
    pub fn meta(&self, key: &str) -> Result<&str> {
        self.metadata
            .get(key)
            .map(String::as_str)
            .ok_or_else(|| DynamicsError::Header {
                path: self.path.clone(),
                why: format!("missing key `{key}` in __metadata__"),
            })
    }

    /// Whether a tensor exists.
    pub fn has(&self, name: &str) -> bool {
        self.st.names().contains(&name)
    }

    fn view(&self, name: &str, dtype: Dtype, shape: &[usize]) -> Result<&'a [u8]> {
        let t = self.st.tensor(name).map_err(|_| self.missing(name))?;
        if t.dtype() != dtype {
            return Err(DynamicsError::TensorDtype {
                path: self.path.clone(),
                tensor: name.to_string(),
                expected: format!("{dtype:?}"),
                found: format!("{:?}", t.dtype()),
            });
        }
        if t.shape() != shape {
            return Err(self.shape_err(name, shape.to_vec(), t.shape().to_vec()));
        }
        Ok(t.data())
    }

    /// The shape of a tensor, if present.
    pub fn shape(&self, name: &str) -> Option<Vec<usize>> {
        self.st.tensor(name).ok().map(|t| t.shape().to_vec())
    }

    /// The shape of a tensor that must be present.
    pub fn required_shape(&self, name: &str) -> Result<Vec<usize>> {
        self.shape(name).ok_or_else(|| self.missing(name))
    }

    pub fn f32(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let b = self.view(name, Dtype::F32, shape)?;
        Ok(b.chunks_exact(4)
            .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// [`Reader::f32`], then every value must be finite (the error names the tensor and the
    /// index of the first bad value).
    pub fn f32_finite(&self, name: &str, shape: &[usize]) -> Result<Vec<f32>> {
        let v = self.f32(name, shape)?;
        if let Some(index) = v.iter().position(|x| !x.is_finite()) {
            return Err(DynamicsError::NonFinite {
                path: self.path.clone(),
                tensor: name.to_string(),
                index,
                value: v[index],
            });
        }
        Ok(v)
    }

    pub fn u32(&self, name: &str, shape: &[usize]) -> Result<Vec<u32>> {
        let b = self.view(name, Dtype::U32, shape)?;
        Ok(b.chunks_exact(4)
            .map(|c| u32::from_le_bytes([c[0], c[1], c[2], c[3]]))
            .collect())
    }

    /// The dtype of a tensor, if it exists.
    pub fn dtype(&self, name: &str) -> Option<Dtype> {
        self.st.tensor(name).ok().map(|t| t.dtype())
    }

    #[cfg(feature = "train")] // only feature data sets store f16
    pub fn f16(&self, name: &str, shape: &[usize]) -> Result<Vec<half::f16>> {
        let b = self.view(name, Dtype::F16, shape)?;
        Ok(b.chunks_exact(2)
            .map(|c| half::f16::from_bits(u16::from_le_bytes([c[0], c[1]])))
            .collect())
    }

    pub fn u8(&self, name: &str, shape: &[usize]) -> Result<Vec<u8>> {
        Ok(self.view(name, Dtype::U8, shape)?.to_vec())
    }

    /// Check `__metadata__["format"]` and `["format_version"]`: a file of another format is a
    /// header error, one of another version a [`DynamicsError::Version`] naming both.
    pub fn expect_format(&self, format: &str, version: u32) -> Result<()> {
        let found = self.meta("format")?;
        if found != format {
            return Err(self.header_err(format!("format is `{found}`, expected `{format}`")));
        }
        let found: u32 = self
            .meta("format_version")?
            .parse()
            .map_err(|e| self.header_err(format!("format_version is not an integer: {e}")))?;
        if found != version {
            return Err(DynamicsError::Version {
                path: self.path.clone(),
                found,
                supported: version,
            });
        }
        Ok(())
    }

    /// The error for a tensor missing from this file.
    fn missing(&self, tensor: &str) -> DynamicsError {
        DynamicsError::MissingTensor {
            path: self.path.clone(),
            tensor: tensor.to_string(),
        }
    }

    /// The error for a tensor of this file with another shape than `expected`.
    pub fn shape_err(
        &self,
        tensor: &str,
        expected: Vec<usize>,
        found: Vec<usize>,
    ) -> DynamicsError {
        DynamicsError::TensorShape {
            path: self.path.clone(),
            tensor: tensor.to_string(),
            expected,
            found,
        }
    }

    /// A header error for this file.
    pub fn header_err(&self, why: impl Into<String>) -> DynamicsError {
        DynamicsError::Header {
            path: self.path.clone(),
            why: why.into(),
        }
    }
}
