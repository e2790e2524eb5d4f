//! NumPy `.npy` (format 1.0) files of the rows a dataset gives, so that another framework can
//! read exactly what msfm trains on (`msfm inspect --rows DIR`).

use std::path::Path;

use crate::DataError;

/// An element type `.npy` can hold, with its NumPy descriptor.
pub trait NpyElement: Copy {
    /// The `descr` of the header: byte order, kind and size.
    const DESCR: &'static str;
    /// The little-endian bytes of one element.
    fn push_le(self, out: &mut Vec<u8>);
}

impl NpyElement for f32 {
    const DESCR: &'static str = "<f4";
    fn push_le(self, out: &mut Vec<u8>) {
        out.extend_from_slice(&self.to_le_bytes());
    }
}

impl NpyElement for u8 {
    const DESCR: &'static str = "|u1";
    fn push_le(self, out: &mut Vec<u8>) {
        out.push(self);
    }
}

/// The bytes of a C-ordered `.npy` array of `shape` holding `values`.
///
/// The header is padded with spaces so that the data starts at a multiple of 64 bytes, as NumPy
/// writes it; the product of `shape` must be `values.len()`.
pub fn npy_bytes<T: NpyElement>(shape: &[usize], values: &[T]) -> Result<Vec<u8>, DataError> {
    let count: usize = shape.iter().product();
    if count != values.len() {
        return Err(DataError::Invalid {
            field: "npy shape",
            value: format!("{shape:?}"),
            reason: "its product must equal the number of values",
        });
    }
    let dims: Vec<String> = shape.iter().map(usize::to_string).collect();
    let shape_text =
        if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header =
        format!("{{'descr': '{}', 'fortran_order': False, 'shape': {shape_text}, }}", T::DESCR);
    // magic (6) + version (2) + header length (2) + header + newline, a multiple of 64.
    let unpadded = 10 + header.len() + 1;
    header.push_str(&" ".repeat(unpadded.next_multiple_of(64) - unpadded));
    header.push('\n');
    let mut out = Vec::with_capacity(10 + header.len() + std::mem::size_of_val(values));
    out.extend_from_slice(b"\x93NUMPY\x01\x00");
    let length = u16::try_from(header.len()).map_err(|_| DataError::Invalid {
        field: "npy shape",
        value: format!("{shape:?}"),
        reason: "the header must fit in 65,535 bytes",
    })?;
    out.extend_from_slice(&length.to_le_bytes());
    out.extend_from_slice(header.as_bytes());
    for &value in values {
        value.push_le(&mut out);
    }
    Ok(out)
}

/// Writes `values` as a `.npy` array of `shape` to `path` atomically
/// ([`msfm_run::write_atomic`]), so that a failed write leaves no partial array.
pub fn write_npy<T: NpyElement>(
    path: &Path,
    shape: &[usize],
    values: &[T],
) -> Result<(), DataError> {
    msfm_run::write_atomic(path, &npy_bytes(shape, values)?)
        .map_err(|e| DataError::Io { path: path.to_path_buf(), message: e.to_string() })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The header NumPy itself writes for these arrays (`np.save` of numpy 2.4), byte for byte.
    #[test]
    fn headers_are_numpys_and_the_data_follows_at_a_64_byte_boundary() {
        let bytes = npy_bytes(&[2, 3], &[1.0f32, 2.0, 3.0, 4.0, 5.0, -0.5]).unwrap();
        let header_len = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
        assert_eq!(&bytes[..8], b"\x93NUMPY\x01\x00");
        assert_eq!((10 + header_len) % 64, 0);
        let header = std::str::from_utf8(&bytes[10..10 + header_len]).unwrap();
        assert_eq!(
            header.trim_end(),
            "{'descr': '<f4', 'fortran_order': False, 'shape': (2, 3), }"
        );
        assert!(header.ends_with('\n'));
        let data = &bytes[10 + header_len..];
        assert_eq!(data.len(), 24);
        assert_eq!(f32::from_le_bytes(data[20..24].try_into().unwrap()), -0.5);
        let vector = npy_bytes(&[4], &[1u8, 0, 1, 1]).unwrap();
        let header_len = u16::from_le_bytes([vector[8], vector[9]]) as usize;
        assert!(
            std::str::from_utf8(&vector[10..10 + header_len])
                .unwrap()
                .contains("'descr': '|u1', 'fortran_order': False, 'shape': (4,), }")
        );
        assert_eq!(&vector[10 + header_len..], &[1, 0, 1, 1]);
    }

    #[test]
    fn a_shape_that_does_not_hold_the_values_is_an_error_and_writes_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("x.npy");
        assert!(
            write_npy(&path, &[2, 2], &[1.0f32; 3]).unwrap_err().to_string().contains("npy shape")
        );
        assert!(std::fs::read_dir(dir.path()).unwrap().next().is_none());
        write_npy(&path, &[3], &[1.0f32; 3]).unwrap();
        assert_eq!(std::fs::read(&path).unwrap().len(), 128 + 12);
    }
}
