//! Bounds-checked cursors over byte buffers, little- or big-endian.
//!
//! NatNet is little-endian, VRPN big-endian (network order); both decoders read through
//! [`Reader`], which returns [`DecodeError::Truncated`] with the offset instead of indexing past
//! the end.

use crate::error::DecodeError;

/// Byte order of multi-byte fields.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Endian {
    /// least significant byte first (NatNet, pcapng as written by x86 hosts, our recordings)
    Little,
    /// most significant byte first (VRPN)
    Big,
}

/// Cursor over a byte buffer.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    endian: Endian,
    what: &'static str,
}

macro_rules! read_num {
    ($name:ident, $t:ty, $n:expr) => {
        #[doc = concat!("Read a `", stringify!($t), "` in the reader's byte order.")]
        pub fn $name(&mut self) -> Result<$t, DecodeError> {
            let a: [u8; $n] = self.array()?;
            Ok(match self.endian {
                Endian::Little => <$t>::from_le_bytes(a),
                Endian::Big => <$t>::from_be_bytes(a),
            })
        }
    };
}

impl<'a> Reader<'a> {
    /// A reader over `buf`; `what` names the message in errors.
    pub fn new(buf: &'a [u8], endian: Endian, what: &'static str) -> Self {
        Reader {
            buf,
            pos: 0,
            endian,
            what,
        }
    }

    /// Rename what is being decoded (errors from here on carry the new name).
    pub fn context(&mut self, what: &'static str) -> &mut Self {
        self.what = what;
        self
    }

    /// Current offset from the start of the buffer.
    pub fn offset(&self) -> usize {
        self.pos
    }

    /// Bytes not yet read.
    pub fn remaining(&self) -> usize {
        self.buf.len().saturating_sub(self.pos)
    }

    /// Take the next `n` bytes.
    pub fn bytes(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        match end.and_then(|end| self.buf.get(self.pos..end).map(|s| (s, end))) {
            Some((s, end)) => {
                self.pos = end;
                Ok(s)
            }
            None => Err(self.truncated(n)),
        }
    }

    /// Skip `n` bytes.
    pub fn skip(&mut self, n: usize) -> Result<(), DecodeError> {
        self.bytes(n).map(|_| ())
    }

    /// The error for a field of `needed` bytes at the current offset.
    pub fn truncated(&self, needed: usize) -> DecodeError {
        DecodeError::Truncated {
            what: self.what,
            offset: self.pos,
            needed,
            available: self.remaining(),
        }
    }

    /// An [`DecodeError::Invalid`] at `offset`.
    pub fn invalid(&self, offset: usize, reason: impl Into<String>) -> DecodeError {
        DecodeError::Invalid {
            what: self.what,
            offset,
            reason: reason.into(),
        }
    }

    /// Take a fixed-size array.
    pub fn array<const N: usize>(&mut self) -> Result<[u8; N], DecodeError> {
        let s = self.bytes(N)?;
        let mut a = [0u8; N];
        a.copy_from_slice(s);
        Ok(a)
    }

    /// Read a `u8`.
    pub fn u8(&mut self) -> Result<u8, DecodeError> {
        let [b] = self.array::<1>()?;
        Ok(b)
    }

    read_num!(u16, u16, 2);
    read_num!(i16, i16, 2);
    read_num!(u32, u32, 4);
    read_num!(i32, i32, 4);
    read_num!(u64, u64, 8);
    read_num!(i64, i64, 8);
    read_num!(f32, f32, 4);
    read_num!(f64, f64, 8);

    /// Read an `i32` count that must be in `0..=max`; errors name the count's offset.
    pub fn count(&mut self, max: usize) -> Result<usize, DecodeError> {
        let at = self.pos;
        let n = self.i32()?;
        match usize::try_from(n) {
            Ok(n) if n <= max => Ok(n),
            _ => Err(self.invalid(at, format!("count {n} outside 0..={max}"))),
        }
    }

    /// Read a NUL-terminated string (NUL consumed, not returned); invalid UTF-8 is replaced.
    pub fn cstr(&mut self) -> Result<String, DecodeError> {
        let rest = self.buf.get(self.pos..).unwrap_or(&[]);
        let nul = rest
            .iter()
            .position(|&b| b == 0)
            .ok_or_else(|| self.invalid(self.pos, "string not NUL-terminated"))?;
        let s = String::from_utf8_lossy(rest.get(..nul).unwrap_or(&[])).into_owned();
        self.pos += nul + 1;
        Ok(s)
    }

    /// Fail with [`DecodeError::Trailing`] unless every byte was consumed.
    pub fn finish(&self) -> Result<(), DecodeError> {
        match self.remaining() {
            0 => Ok(()),
            extra => Err(DecodeError::Trailing {
                what: self.what,
                offset: self.pos,
                extra,
            }),
        }
    }
}

/// Text of a fixed-size NUL-padded field up to its first NUL.
pub fn fixed_str(b: &[u8]) -> String {
    let end = b.iter().position(|&c| c == 0).unwrap_or(b.len());
    String::from_utf8_lossy(b.get(..end).unwrap_or(&[])).into_owned()
}

/// Growable little- or big-endian writer (encoders for what clients send and for recordings).
#[derive(Debug, Clone)]
pub struct Writer {
    buf: Vec<u8>,
    endian: Endian,
}

macro_rules! write_num {
    ($name:ident, $t:ty) => {
        #[doc = concat!("Append a `", stringify!($t), "` in the writer's byte order.")]
        pub fn $name(&mut self, v: $t) -> &mut Self {
            match self.endian {
                Endian::Little => self.buf.extend_from_slice(&v.to_le_bytes()),
                Endian::Big => self.buf.extend_from_slice(&v.to_be_bytes()),
            }
            self
        }
    };
}

impl Writer {
    /// An empty writer.
    pub fn new(endian: Endian) -> Writer {
        Writer {
            buf: Vec::new(),
            endian,
        }
    }

    /// Append raw bytes.
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        self.buf.extend_from_slice(b);
        self
    }

    /// Append a `u8`.
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.buf.push(v);
        self
    }

    write_num!(u16, u16);
    write_num!(i16, i16);
    write_num!(u32, u32);
    write_num!(i32, i32);
    write_num!(u64, u64);
    write_num!(f32, f32);
    write_num!(f64, f64);

    /// Bytes written so far.
    pub fn len(&self) -> usize {
        self.buf.len()
    }

    /// Whether nothing was written.
    pub fn is_empty(&self) -> bool {
        self.buf.is_empty()
    }

    /// The bytes.
    pub fn into_vec(self) -> Vec<u8> {
        self.buf
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_both_byte_orders_and_names_offsets() {
        let b = [0x01, 0x02, 0x03, 0x04, 0x05];
        let mut le = Reader::new(&b, Endian::Little, "t");
        assert_eq!(le.u32().unwrap(), 0x0403_0201);
        let mut be = Reader::new(&b, Endian::Big, "t");
        assert_eq!(be.u32().unwrap(), 0x0102_0304);
        let err = be.u16().unwrap_err();
        assert_eq!(
            err,
            DecodeError::Truncated {
                what: "t",
                offset: 4,
                needed: 2,
                available: 1
            }
        );
        assert_eq!(err.offset(), 4);
    }

    #[test]
    fn counts_are_bounded() {
        let b = (-1i32).to_le_bytes();
        let err = Reader::new(&b, Endian::Little, "c").count(10).unwrap_err();
        assert!(err.to_string().contains("offset 0"), "{err}");
    }

    #[test]
    fn cstr_needs_its_nul() {
        let mut r = Reader::new(b"ab\0cd", Endian::Little, "s");
        assert_eq!(r.cstr().unwrap(), "ab");
        assert!(matches!(
            r.cstr(),
            Err(DecodeError::Invalid { offset: 3, .. })
        ));
    }
}
