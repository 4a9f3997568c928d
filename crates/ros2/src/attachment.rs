//! What rmw_zenoh attaches to each sample it publishes (its
//! `attachment_helpers.cpp`, serialised with zenoh-cpp's `ext`
//! serializer): the sequence number (`int64`, from 1 for each
//! publisher), the source timestamp (`int64`, ns since the Unix epoch) and
//! the source gid (16 bytes, as a sequence: its length as a LEB128 varint,
//! 16, then the bytes) — 33 bytes, little endian.

/// A sample's attachment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Attachment {
    pub sequence: i64,
    pub source_timestamp_ns: i64,
    pub source_gid: [u8; 16],
}

/// An attachment that is not rmw_zenoh's.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum AttachmentError {
    #[error("attachment of {0} bytes; rmw_zenoh's has 33")]
    Length(usize),
    #[error("attachment gid of length {0}; rmw_zenoh's has 16")]
    GidLength(u8),
}

impl Attachment {
    pub const LEN: usize = 33;

    pub fn encode(&self) -> Vec<u8> {
        let mut out = Vec::with_capacity(Self::LEN);
        out.extend(self.sequence.to_le_bytes());
        out.extend(self.source_timestamp_ns.to_le_bytes());
        out.push(16);
        out.extend(self.source_gid);
        out
    }

    pub fn decode(bytes: &[u8]) -> Result<Self, AttachmentError> {
        if bytes.len() != Self::LEN {
            return Err(AttachmentError::Length(bytes.len()));
        }
        if bytes[16] != 16 {
            return Err(AttachmentError::GidLength(bytes[16]));
        }
        let i64_at = |i: usize| {
            let mut b = [0u8; 8];
            b.copy_from_slice(&bytes[i..i + 8]);
            i64::from_le_bytes(b)
        };
        let mut gid = [0u8; 16];
        gid.copy_from_slice(&bytes[17..]);
        Ok(Attachment {
            sequence: i64_at(0),
            source_timestamp_ns: i64_at(8),
            source_gid: gid,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_and_refuses_what_is_not_one() {
        let a = Attachment {
            sequence: 7,
            source_timestamp_ns: 1_700_000_000_123_456_789,
            source_gid: [3; 16],
        };
        let b = a.encode();
        assert_eq!(b.len(), 33);
        assert_eq!(&b[..8], &7i64.to_le_bytes());
        assert_eq!(b[16], 16);
        assert_eq!(Attachment::decode(&b), Ok(a));
        assert_eq!(
            Attachment::decode(&b[..32]),
            Err(AttachmentError::Length(32))
        );
        let mut bad = b.clone();
        bad[16] = 8;
        assert_eq!(Attachment::decode(&bad), Err(AttachmentError::GidLength(8)));
    }
}
