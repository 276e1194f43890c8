//! Little-endian readers and writers over packet data, bounds-checked.
//!
//! All CRTP layouts are packed little-endian structs. Decoders read through [`Reader`], which
//! returns [`DecodeError::Truncated`] instead of indexing past the end; encoders write through
//! [`Writer`], which holds at most [`MAX_DATA`] bytes.

use crate::error::DecodeError;
use crate::packet::{MAX_DATA, Packet, PacketError};

/// Cursor over a packet's data bytes.
#[derive(Debug, Clone)]
pub struct Reader<'a> {
    buf: &'a [u8],
    pos: usize,
    what: &'static str,
}

impl<'a> Reader<'a> {
    /// A reader over `buf`; `what` names the command in error messages.
    pub fn new(buf: &'a [u8], what: &'static str) -> Self {
        Reader { buf, pos: 0, what }
    }

    /// Current offset from the start of the data.
    pub fn offset(&self) -> usize {
        self.pos
    }

    /// Bytes not yet read.
    pub fn remaining(&self) -> &'a [u8] {
        self.buf.get(self.pos..).unwrap_or(&[])
    }

    /// Take the next `n` bytes.
    pub fn bytes(&mut self, n: usize) -> Result<&'a [u8], DecodeError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.buf.len());
        match end {
            Some(end) => {
                let s = &self.buf[self.pos..end];
                self.pos = end;
                Ok(s)
            }
            None => Err(DecodeError::Truncated {
                what: self.what,
                offset: self.pos,
                needed: n,
                len: self.buf.len(),
            }),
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
        Ok(self.array::<1>()?[0])
    }

    /// Read an `i8`.
    pub fn i8(&mut self) -> Result<i8, DecodeError> {
        Ok(i8::from_le_bytes(self.array()?))
    }

    /// Read a little-endian `u16`.
    pub fn u16(&mut self) -> Result<u16, DecodeError> {
        Ok(u16::from_le_bytes(self.array()?))
    }

    /// Read a little-endian `i16`.
    pub fn i16(&mut self) -> Result<i16, DecodeError> {
        Ok(i16::from_le_bytes(self.array()?))
    }

    /// Read a little-endian 24-bit unsigned integer (log timestamps).
    pub fn u24(&mut self) -> Result<u32, DecodeError> {
        let [a, b, c] = self.array()?;
        Ok(u32::from_le_bytes([a, b, c, 0]))
    }

    /// Read a little-endian `u32`.
    pub fn u32(&mut self) -> Result<u32, DecodeError> {
        Ok(u32::from_le_bytes(self.array()?))
    }

    /// Read a little-endian `i32`.
    pub fn i32(&mut self) -> Result<i32, DecodeError> {
        Ok(i32::from_le_bytes(self.array()?))
    }

    /// Read a little-endian `u64`.
    pub fn u64(&mut self) -> Result<u64, DecodeError> {
        Ok(u64::from_le_bytes(self.array()?))
    }

    /// Read a little-endian `i64`.
    pub fn i64(&mut self) -> Result<i64, DecodeError> {
        Ok(i64::from_le_bytes(self.array()?))
    }

    /// Read a little-endian IEEE-754 `f32`.
    pub fn f32(&mut self) -> Result<f32, DecodeError> {
        Ok(f32::from_le_bytes(self.array()?))
    }

    /// Read a little-endian IEEE-754 `f64`.
    pub fn f64(&mut self) -> Result<f64, DecodeError> {
        Ok(f64::from_le_bytes(self.array()?))
    }

    /// Read a NUL-terminated string (the NUL is consumed, not returned). Non-UTF-8 bytes are
    /// replaced, so a name from the radio never fails to display.
    pub fn cstr(&mut self) -> Result<String, DecodeError> {
        let rest = self.remaining();
        let nul = rest
            .iter()
            .position(|&b| b == 0)
            .ok_or(DecodeError::Invalid {
                what: self.what,
                offset: self.pos,
                reason: "string not NUL-terminated",
            })?;
        let s = String::from_utf8_lossy(&rest[..nul]).into_owned();
        self.pos += nul + 1;
        Ok(s)
    }

    /// Fail with [`DecodeError::Length`] unless every byte was consumed.
    pub fn finish(&self) -> Result<(), DecodeError> {
        if self.pos == self.buf.len() {
            Ok(())
        } else {
            Err(DecodeError::Length {
                what: self.what,
                expected: self.pos,
                got: self.buf.len(),
            })
        }
    }
}

/// Builder for packet data; silently bounded at [`MAX_DATA`] bytes, with the overflow reported
/// when the packet is made.
#[derive(Debug, Clone)]
pub struct Writer {
    buf: [u8; MAX_DATA],
    len: usize,
    overflow: usize,
}

impl Default for Writer {
    fn default() -> Self {
        Writer::new()
    }
}

impl Writer {
    /// An empty writer.
    pub const fn new() -> Self {
        Writer {
            buf: [0; MAX_DATA],
            len: 0,
            overflow: 0,
        }
    }

    /// Append raw bytes.
    pub fn bytes(&mut self, b: &[u8]) -> &mut Self {
        let room = MAX_DATA - self.len;
        let n = b.len().min(room);
        self.buf[self.len..self.len + n].copy_from_slice(&b[..n]);
        self.len += n;
        self.overflow += b.len() - n;
        self
    }

    /// Append a `u8`.
    pub fn u8(&mut self, v: u8) -> &mut Self {
        self.bytes(&[v])
    }

    /// Append a little-endian `u16`.
    pub fn u16(&mut self, v: u16) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }

    /// Append a little-endian `i16`.
    pub fn i16(&mut self, v: i16) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }

    /// Append a little-endian 24-bit value (the top byte of `v` is dropped).
    pub fn u24(&mut self, v: u32) -> &mut Self {
        let b = v.to_le_bytes();
        self.bytes(&b[..3])
    }

    /// Append a little-endian `u32`.
    pub fn u32(&mut self, v: u32) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }

    /// Append a little-endian `i32`.
    pub fn i32(&mut self, v: i32) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }

    /// Append a little-endian `f32`.
    pub fn f32(&mut self, v: f32) -> &mut Self {
        self.bytes(&v.to_le_bytes())
    }

    /// Append a string and its terminating NUL.
    pub fn cstr(&mut self, s: &str) -> &mut Self {
        self.bytes(s.as_bytes());
        self.u8(0)
    }

    /// The bytes written so far.
    pub fn as_slice(&self) -> &[u8] {
        &self.buf[..self.len]
    }

    /// Make a packet on `port`/`channel` from the bytes written.
    pub fn packet(&self, port: u8, channel: u8) -> Result<Packet, PacketError> {
        if self.overflow > 0 {
            return Err(PacketError::TooLong {
                len: self.len + self.overflow,
            });
        }
        Packet::new(port, channel, self.as_slice())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reader_bounds() {
        let mut r = Reader::new(&[1, 2, 3], "test");
        assert_eq!(r.u16().unwrap(), 0x0201);
        assert!(matches!(
            r.u16(),
            Err(DecodeError::Truncated {
                offset: 2,
                needed: 2,
                len: 3,
                ..
            })
        ));
        assert_eq!(r.u8().unwrap(), 3);
        assert!(r.finish().is_ok());
        let mut r = Reader::new(b"ab\0cd", "test");
        assert_eq!(r.cstr().unwrap(), "ab");
        assert!(r.cstr().is_err());
    }

    #[test]
    fn writer_overflow_is_reported() {
        let mut w = Writer::new();
        w.bytes(&[0; 29]).u16(7);
        assert_eq!(w.as_slice().len(), 30);
        assert_eq!(w.packet(2, 0), Err(PacketError::TooLong { len: 31 }));
    }
}
