//! CDR (OMG XCDR1, "plain CDR"), the serialization ROS 2 puts on the wire and in bags.
//!
//! A message is a 4-byte encapsulation header (`00 01 00 00`: CDR little endian; `00 00 00 00`:
//! big endian) then its fields in order, each primitive aligned to its own size counted from
//! the end of that header. Strings are a `u32` length that counts a closing NUL, the bytes
//! and the NUL; sequences a `u32` count then the elements; fixed arrays just the elements.
//! The writer always writes little endian (what every ROS 2 middleware on x86/ARM emits);
//! the reader takes either byte order.

use crate::CdrError;

/// The encapsulation header of little-endian CDR.
pub const CDR_LE: [u8; 4] = [0x00, 0x01, 0x00, 0x00];
/// The encapsulation header of big-endian CDR.
pub const CDR_BE: [u8; 4] = [0x00, 0x00, 0x00, 0x00];

/// Serializes one message into a buffer that starts with the little-endian header.
#[derive(Debug, Clone)]
pub struct CdrWriter {
    buf: Vec<u8>,
}

impl Default for CdrWriter {
    fn default() -> Self {
        Self::with_capacity(64)
    }
}

impl CdrWriter {
    /// A writer whose buffer holds `capacity` body bytes before it grows.
    pub fn with_capacity(capacity: usize) -> Self {
        let mut buf = Vec::with_capacity(capacity + 4);
        buf.extend_from_slice(&CDR_LE);
        Self { buf }
    }

    /// A writer that reuses `buf`'s allocation (its contents are dropped).
    pub fn from_buffer(mut buf: Vec<u8>) -> Self {
        buf.clear();
        buf.extend_from_slice(&CDR_LE);
        Self { buf }
    }

    /// Pad with zeros so that the next byte's offset (after the header) is a multiple of `n`.
    fn align(&mut self, n: usize) {
        let pos = self.buf.len() - 4;
        let pad = (n - pos % n) % n;
        self.buf.resize(self.buf.len() + pad, 0);
    }

    pub fn u8(&mut self, v: u8) {
        self.buf.push(v);
    }

    pub fn bool(&mut self, v: bool) {
        self.buf.push(u8::from(v));
    }

    pub fn u32(&mut self, v: u32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn i32(&mut self, v: i32) {
        self.align(4);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    pub fn f64(&mut self, v: f64) {
        self.align(8);
        self.buf.extend_from_slice(&v.to_le_bytes());
    }

    /// A length for a string or sequence; CDR lengths are `u32`.
    fn len(&mut self, n: usize) {
        self.u32(u32::try_from(n).expect("a CDR string or sequence holds under 4 GiB"));
    }

    pub fn string(&mut self, s: &str) {
        self.len(s.len() + 1);
        self.buf.extend_from_slice(s.as_bytes());
        self.buf.push(0);
    }

    /// `uint8[]`: a count, then the bytes.
    pub fn bytes(&mut self, b: &[u8]) {
        self.len(b.len());
        self.buf.extend_from_slice(b);
    }

    /// `float64[]`: a count, then the values.
    pub fn f64_seq(&mut self, v: &[f64]) {
        self.len(v.len());
        for &x in v {
            self.f64(x);
        }
    }

    /// `float64[N]`: the values only.
    pub fn f64_array(&mut self, v: &[f64]) {
        for &x in v {
            self.f64(x);
        }
    }

    /// The serialized message, header included.
    pub fn finish(self) -> Vec<u8> {
        self.buf
    }
}

/// Reads one serialized message: checks the header, then fields in order; every read is
/// bounds-checked and names the offset and what it was reading when the data runs out.
#[derive(Debug, Clone)]
pub struct CdrReader<'a> {
    body: &'a [u8],
    pos: usize,
    little: bool,
}

impl<'a> CdrReader<'a> {
    pub fn new(data: &'a [u8]) -> Result<Self, CdrError> {
        let head: [u8; 4] =
            data.get(..4)
                .and_then(|h| h.try_into().ok())
                .ok_or(CdrError::Truncated {
                    what: "the encapsulation header",
                    at: 0,
                    need: 4,
                    have: data.len(),
                })?;
        // Byte 1 is the representation (0 = CDR_BE, 1 = CDR_LE); bytes 2..4 are options.
        let little = match (head[0], head[1]) {
            (0, 1) => true,
            (0, 0) => false,
            _ => return Err(CdrError::Header(head)),
        };
        Ok(Self {
            body: &data[4..],
            pos: 0,
            little,
        })
    }

    fn take(&mut self, n: usize, what: &'static str) -> Result<&'a [u8], CdrError> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.body.len());
        let end = end.ok_or(CdrError::Truncated {
            what,
            at: self.pos + 4,
            need: n,
            have: self.body.len().saturating_sub(self.pos),
        })?;
        let s = &self.body[self.pos..end];
        self.pos = end;
        Ok(s)
    }

    fn align(&mut self, n: usize, what: &'static str) -> Result<(), CdrError> {
        let pad = (n - self.pos % n) % n;
        self.take(pad, what).map(|_| ())
    }

    /// An `N`-byte number, aligned to its size, in the message's byte order.
    fn number<T, const N: usize>(
        &mut self,
        what: &'static str,
        from_le: fn([u8; N]) -> T,
        from_be: fn([u8; N]) -> T,
    ) -> Result<T, CdrError> {
        self.align(N, what)?;
        let s = self.take(N, what)?;
        let b = s.try_into().expect("take returns N bytes");
        Ok(if self.little { from_le(b) } else { from_be(b) })
    }

    pub fn u8(&mut self, what: &'static str) -> Result<u8, CdrError> {
        Ok(self.take(1, what)?[0])
    }

    pub fn bool(&mut self, what: &'static str) -> Result<bool, CdrError> {
        Ok(self.u8(what)? != 0)
    }

    pub fn u32(&mut self, what: &'static str) -> Result<u32, CdrError> {
        self.number(what, u32::from_le_bytes, u32::from_be_bytes)
    }

    pub fn i32(&mut self, what: &'static str) -> Result<i32, CdrError> {
        self.number(what, i32::from_le_bytes, i32::from_be_bytes)
    }

    pub fn f64(&mut self, what: &'static str) -> Result<f64, CdrError> {
        self.number(what, f64::from_le_bytes, f64::from_be_bytes)
    }

    pub fn string(&mut self, what: &'static str) -> Result<String, CdrError> {
        let n = self.u32(what)? as usize;
        let s = self.take(n, what)?;
        // The length counts the closing NUL; some writers send 0 for an empty string.
        let s = s.strip_suffix(&[0]).unwrap_or(s);
        String::from_utf8(s.to_vec()).map_err(|_| CdrError::Utf8 { what })
    }

    /// `uint8[]`, borrowed from the message.
    pub fn bytes(&mut self, what: &'static str) -> Result<&'a [u8], CdrError> {
        let n = self.u32(what)? as usize;
        self.take(n, what)
    }

    pub fn f64_seq(&mut self, what: &'static str) -> Result<Vec<f64>, CdrError> {
        let n = self.u32(what)? as usize;
        // Refuse a count the remaining bytes cannot hold before allocating for it.
        let left = self.body.len().saturating_sub(self.pos);
        if n > left / 8 + 1 {
            return Err(CdrError::Truncated {
                what,
                at: self.pos + 4,
                need: n.saturating_mul(8),
                have: left,
            });
        }
        (0..n).map(|_| self.f64(what)).collect()
    }

    pub fn f64_array<const N: usize>(&mut self, what: &'static str) -> Result<[f64; N], CdrError> {
        let mut out = [0.0; N];
        for x in &mut out {
            *x = self.f64(what)?;
        }
        Ok(out)
    }
}
