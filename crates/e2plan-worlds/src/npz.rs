//! `.npz` archives (a zip of `.npy` arrays, what `np.savez` writes and `np.load` reads).

use std::fs::File;
use std::io::{self, BufReader, Read, Seek, Write};
use std::path::{Path, PathBuf};

use npyz::{AutoSerialize, Deserialize, NpyFile, WriterBuilder};
use zip::write::SimpleFileOptions;
use zip::{CompressionMethod, DateTime, ZipArchive, ZipWriter};

use crate::error::{Error, Result};

/// Writes named arrays into an `.npz` archive (deflate-compressed, fixed timestamps so the
/// same arrays give the same bytes).
///
/// An archive abandoned before [`NpzWriter::finish`] (an error while writing, a full disk) is
/// dropped silently: its file is a temporary that the atomic writer removes, and the zip
/// writer's own attempt to finish it on drop would only print a second message.
pub struct NpzWriter<W: Write + Seek> {
    zip: Option<ZipWriter<W>>,
}

impl<W: Write + Seek> Drop for NpzWriter<W> {
    fn drop(&mut self) {
        if let Some(zip) = self.zip.take() {
            std::mem::forget(zip);
        }
    }
}

impl<W: Write + Seek> NpzWriter<W> {
    /// Starts an archive on `w`.
    pub fn new(w: W) -> Self {
        Self {
            zip: Some(ZipWriter::new(w)),
        }
    }

    fn zip(&mut self) -> &mut ZipWriter<W> {
        self.zip
            .as_mut()
            .expect("an archive is written until finish")
    }

    /// Adds array `name` with the given shape (C order).
    ///
    /// # Errors
    /// An I/O error from the zip or npy writer.
    pub fn add<T: AutoSerialize>(
        &mut self,
        name: &str,
        shape: &[usize],
        data: &[T],
    ) -> io::Result<()> {
        debug_assert_eq!(shape.iter().product::<usize>(), data.len());
        let bytes = std::mem::size_of_val(data);
        let options = SimpleFileOptions::default()
            .compression_method(CompressionMethod::Deflated)
            .last_modified_time(DateTime::default())
            .compression_level(Some(1))
            .large_file(bytes >= u32::MAX as usize / 2);
        self.zip()
            .start_file(format!("{name}.npy"), options)
            .map_err(io::Error::other)?;
        let shape: Vec<u64> = shape.iter().map(|&s| s as u64).collect();
        // Serialise to memory first: element-by-element writes into the deflate stream are
        // several times slower than one large write.
        let mut buf = Vec::with_capacity(bytes + 128);
        let mut w = npyz::WriteOptions::new()
            .default_dtype()
            .shape(&shape)
            .writer(&mut buf)
            .begin_nd()?;
        w.extend(data.iter())?;
        w.finish()?;
        self.zip().write_all(&buf)
    }

    /// Finishes the archive.
    ///
    /// # Errors
    /// An I/O error from the zip writer.
    pub fn finish(mut self) -> io::Result<W> {
        let zip = self.zip.take().expect("an archive is finished once");
        zip.finish().map_err(io::Error::other)
    }
}

/// One array's header: name, numpy dtype string and shape.
#[derive(Clone, Debug, PartialEq, serde::Serialize)]
pub struct ArrayInfo {
    /// Array name (the member name without `.npy`).
    pub name: String,
    /// numpy dtype, e.g. `<f4`.
    pub dtype: String,
    /// Shape.
    pub shape: Vec<u64>,
}

/// An `.npz` archive opened for reading, with errors that name the file and the array.
pub struct NpzReader {
    path: PathBuf,
    zip: ZipArchive<BufReader<File>>,
}

impl NpzReader {
    /// Opens `path`.
    ///
    /// # Errors
    /// [`Error::File`] when the file is missing or is not a zip archive.
    pub fn open(path: &Path) -> Result<Self> {
        let file = File::open(path).map_err(|e| Error::file(path, format!("cannot open: {e}")))?;
        let zip = ZipArchive::new(BufReader::new(file)).map_err(|e| {
            Error::file(
                path,
                format!(
                    "expected an .npz archive (a zip of .npy arrays), found something else ({e})"
                ),
            )
        })?;
        Ok(Self {
            path: path.to_owned(),
            zip,
        })
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    /// Array names, in archive order.
    pub fn names(&self) -> Vec<String> {
        self.zip
            .file_names()
            .filter_map(npyz::npz::array_name_from_file_name)
            .map(str::to_owned)
            .collect()
    }

    /// Whether the archive holds `name`.
    pub fn contains(&self, name: &str) -> bool {
        self.zip.index_for_name(&format!("{name}.npy")).is_some()
    }

    fn npy(&mut self, name: &str) -> Result<NpyFile<impl Read + '_>> {
        let path = self.path.clone();
        let mut file = self.zip.by_name(&format!("{name}.npy")).map_err(|e| {
            Error::file(
                &path,
                format!("array `{name}`: expected it in the archive, {e}"),
            )
        })?;
        let stored = file.size();
        let bad = |what: String| {
            Error::file(
                &path,
                format!("array `{name}`: not a valid .npy array ({what})"),
            )
        };
        // The header is read and its shape checked here, before the npy parser sees it: a
        // shape whose element count overflows, or whose data the archive cannot hold, is
        // refused before anything is allocated for it (the parser multiplies unchecked).
        let (header, start) = read_header(&mut file).map_err(bad)?;
        let dict = String::from_utf8_lossy(&header[start..]);
        if let Some(shape) = declared_shape(&dict) {
            let item = declared_item_bytes(&dict).unwrap_or(1);
            let bytes = shape.iter().try_fold(item, |n, &d| n.checked_mul(d));
            if bytes.is_none_or(|b| b > stored) {
                return Err(Error::file(
                    &path,
                    format!(
                        "array `{name}`: the header declares shape {shape:?}, more data than the {stored} bytes stored"
                    ),
                ));
            }
        }
        NpyFile::new(std::io::Cursor::new(header).chain(file)).map_err(|e| {
            // The header parser's message can span many lines: its first says what is wrong.
            let text = e.to_string();
            bad(text
                .lines()
                .next()
                .unwrap_or("unreadable header")
                .trim()
                .to_owned())
        })
    }

    /// The header of `name`.
    ///
    /// # Errors
    /// [`Error::File`] naming the array when it is missing or unreadable.
    pub fn info(&mut self, name: &str) -> Result<ArrayInfo> {
        let npy = self.npy(name)?;
        Ok(ArrayInfo {
            name: name.to_owned(),
            dtype: dtype_name(&npy.dtype()),
            shape: npy.shape().to_vec(),
        })
    }

    /// Headers of every array.
    ///
    /// # Errors
    /// As [`NpzReader::info`].
    pub fn infos(&mut self) -> Result<Vec<ArrayInfo>> {
        self.names().iter().map(|n| self.info(n)).collect()
    }

    /// Reads `name` as `T`, requiring its dtype to be exactly `T`'s and its shape to match
    /// `shape` (`None` entries match any size). Returns the data and the actual shape.
    ///
    /// # Errors
    /// [`Error::File`] naming the array, the expected and the found dtype or shape.
    pub fn read<T: Deserialize + AutoSerialize>(
        &mut self,
        name: &str,
        shape: &[Option<u64>],
    ) -> Result<(Vec<T>, Vec<u64>)> {
        let path = self.path.clone();
        let npy = self.npy(name)?;
        let expected = dtype_name(&T::default_dtype());
        let found = dtype_name(&npy.dtype());
        if expected != found {
            return Err(Error::file(
                &path,
                format!("array `{name}`: expected dtype {expected}, found {found}"),
            ));
        }
        let actual = npy.shape().to_vec();
        check_shape(&path, name, shape, &actual)?;
        if npy.order() != npyz::Order::C {
            return Err(Error::file(
                &path,
                format!("array `{name}`: expected C order, found Fortran order"),
            ));
        }
        let data = npy.into_vec::<T>().map_err(|e| {
            Error::file(
                &path,
                format!("array `{name}`: truncated or corrupt data ({e})"),
            )
        })?;
        Ok((data, actual))
    }

    /// Reads `name` as f64 whatever its numeric dtype (for legacy files).
    ///
    /// # Errors
    /// [`Error::File`] for a non-numeric dtype, a shape mismatch or corrupt data.
    pub fn read_as_f64(
        &mut self,
        name: &str,
        shape: &[Option<u64>],
    ) -> Result<(Vec<f64>, Vec<u64>)> {
        let dtype = self.info(name)?.dtype;
        macro_rules! convert {
            ($t:ty) => {{
                let (v, s) = self.read::<$t>(name, shape)?;
                Ok((v.into_iter().map(|x| x as f64).collect(), s))
            }};
        }
        match dtype.as_str() {
            "<f8" => self.read::<f64>(name, shape),
            "<f4" => convert!(f32),
            "|u1" => convert!(u8),
            "|i1" => convert!(i8),
            "<i4" => convert!(i32),
            "<i8" => convert!(i64),
            "|b1" => {
                let (v, s) = self.read::<bool>(name, shape)?;
                Ok((v.into_iter().map(|x| f64::from(u8::from(x))).collect(), s))
            }
            other => Err(Error::file(
                &self.path,
                format!("array `{name}`: expected a numeric dtype, found {other}"),
            )),
        }
    }
}

/// The magic string, version and header of an `.npy` stream (at most 64 KiB of header), and
/// where its dictionary starts.
fn read_header(r: &mut impl Read) -> std::result::Result<(Vec<u8>, usize), String> {
    let mut header = vec![0u8; 10];
    r.read_exact(&mut header)
        .map_err(|e| format!("no .npy header: {e}"))?;
    if &header[..6] != b"\x93NUMPY" {
        return Err("no .npy magic string".into());
    }
    let (len, start) = match header[6] {
        1 => (u16::from_le_bytes([header[8], header[9]]) as usize, 10),
        2 | 3 => {
            let mut more = [0u8; 2];
            r.read_exact(&mut more)
                .map_err(|e| format!("a truncated header: {e}"))?;
            header.extend(more);
            let len = u32::from_le_bytes([header[8], header[9], more[0], more[1]]) as usize;
            (len, 12)
        }
        v => return Err(format!("an unknown .npy version {v}")),
    };
    if len > 1 << 16 {
        return Err(format!("a header of {len} bytes"));
    }
    let mut dict = vec![0u8; len];
    r.read_exact(&mut dict)
        .map_err(|e| format!("a truncated header: {e}"))?;
    header.extend(dict);
    Ok((header, start))
}

/// The `'shape': (…)` of an `.npy` header dictionary, if it reads as a tuple of integers.
fn declared_shape(dict: &str) -> Option<Vec<u64>> {
    let after = &dict[dict.find("'shape'")? + "'shape'".len()..];
    let tuple = &after[after.find('(')? + 1..];
    let tuple = &tuple[..tuple.find(')')?];
    tuple
        .split(',')
        .map(str::trim)
        .filter(|d| !d.is_empty())
        .map(|d| d.parse::<u64>().ok())
        .collect()
}

/// The item size of the `'descr'` of an `.npy` header dictionary (`'<f4'`: 4), if it names
/// one.
fn declared_item_bytes(dict: &str) -> Option<u64> {
    let after = &dict[dict.find("'descr'")? + "'descr'".len()..];
    let descr = &after[after.find('\'')? + 1..];
    let descr = &descr[..descr.find('\'')?];
    descr.get(2..)?.parse().ok()
}

/// numpy's dtype string without Python quotes, e.g. `<f4`.
fn dtype_name(d: &npyz::DType) -> String {
    d.descr().trim_matches('\'').to_owned()
}

fn check_shape(path: &Path, name: &str, expected: &[Option<u64>], actual: &[u64]) -> Result<()> {
    let fits = expected.len() == actual.len()
        && expected
            .iter()
            .zip(actual)
            .all(|(e, a)| e.is_none_or(|e| e == *a));
    if fits {
        return Ok(());
    }
    let show: Vec<String> = expected
        .iter()
        .map(|e| e.map_or("*".to_owned(), |v| v.to_string()))
        .collect();
    Err(Error::file(
        path,
        format!(
            "array `{name}`: expected shape ({}), found {:?}",
            show.join(", "),
            actual
        ),
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    use std::fs;

    use crate::atomic::write_atomically;

    #[test]
    fn round_trip_and_errors() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("a.npz");
        write_atomically(&path, |w| {
            let mut npz = NpzWriter::new(w);
            npz.add("x", &[2, 3], &[1.0f32, 2.0, 3.0, 4.0, 5.0, 6.0])?;
            npz.add("s/y", &[2], &[7u8, 8])?;
            npz.finish().map(|_| ())
        })
        .unwrap();
        let mut r = NpzReader::open(&path).unwrap();
        assert_eq!(r.names(), ["x", "s/y"]);
        let (x, shape) = r.read::<f32>("x", &[Some(2), None]).unwrap();
        assert_eq!(x, [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]);
        assert_eq!(shape, [2, 3]);
        let e = r
            .read::<f32>("x", &[Some(3), None])
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("array `x`") && e.contains("expected shape (3, *)"),
            "{e}"
        );
        let e = r.read::<f64>("x", &[None, None]).unwrap_err().to_string();
        assert!(e.contains("expected dtype <f8, found <f4"), "{e}");
        let e = r.read::<f32>("missing", &[None]).unwrap_err().to_string();
        assert!(e.contains("array `missing`"), "{e}");
        assert_eq!(r.read_as_f64("s/y", &[Some(2)]).unwrap().0, [7.0, 8.0]);
    }

    #[test]
    fn foreign_and_truncated_files_are_rejected() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("junk.npz");
        fs::write(&path, b"not a zip at all").unwrap();
        let e = NpzReader::open(&path).err().unwrap().to_string();
        assert!(e.contains("expected an .npz archive"), "{e}");
        let good = dir.path().join("good.npz");
        write_atomically(&good, |w| {
            let mut npz = NpzWriter::new(w);
            npz.add("x", &[1000], &vec![1.5f64; 1000])?;
            npz.finish().map(|_| ())
        })
        .unwrap();
        let bytes = fs::read(&good).unwrap();
        fs::write(&path, &bytes[..bytes.len() / 2]).unwrap();
        assert!(NpzReader::open(&path).is_err());
        assert!(
            NpzReader::open(&dir.path().join("nope.npz"))
                .err()
                .unwrap()
                .to_string()
                .contains("cannot open")
        );
    }
}
