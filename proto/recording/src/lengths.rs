//! Checks every length prefix inside an MCAP record against the bytes the record has, before
//! the record is parsed.
//!
//! The `mcap` crate's record parser (binrw underneath) reserves a string's claimed length
//! before reading it, so a four-byte prefix can ask for 4 GiB inside a record of twenty bytes.
//! The reader bounds a whole record's length already; this bounds what is inside it, so that
//! what a damaged or hostile file can make the reader allocate is never more than the file
//! holds. Layouts follow the MCAP specification's record definitions.

use mcap::records::op;

/// Walks `body`, the record of `opcode`, through every variable-length field it has; an error
/// names the field whose length prefix claims more bytes than the record holds. Records
/// without variable-length fields, and unknown opcodes (which the reader skips), pass.
pub(crate) fn check(opcode: u8, body: &[u8]) -> Result<(), String> {
    let mut at = Fields {
        body,
        at: 0,
        record: record_name(opcode),
    };
    match opcode {
        op::HEADER => {
            at.string("profile")?;
            at.string("library")?;
        }
        op::SCHEMA => {
            at.skip(2, "id")?;
            at.string("name")?;
            at.string("encoding")?;
            at.bytes_u32("data")?;
        }
        op::CHANNEL => {
            at.skip(4, "id and schema id")?;
            at.string("topic")?;
            at.string("message encoding")?;
            at.string_map("metadata")?;
        }
        op::CHUNK => {
            at.skip(28, "times, size and CRC")?;
            at.string("compression")?;
            at.bytes_u64("records")?;
        }
        op::MESSAGE_INDEX => {
            at.skip(2, "channel id")?;
            at.bytes_u32("entries")?;
        }
        op::CHUNK_INDEX => {
            at.skip(32, "times, offset and length")?;
            at.bytes_u32("message index offsets")?;
            at.skip(8, "message index length")?;
            at.string("compression")?;
            at.skip(16, "sizes")?;
        }
        op::ATTACHMENT => {
            at.skip(16, "times")?;
            at.string("name")?;
            at.string("media type")?;
            at.bytes_u64("data")?;
            at.skip(4, "CRC")?;
        }
        op::ATTACHMENT_INDEX => {
            at.skip(40, "offset, length, times and size")?;
            at.string("name")?;
            at.string("media type")?;
        }
        op::STATISTICS => {
            at.skip(42, "counts and times")?;
            at.bytes_u32("channel message counts")?;
        }
        op::METADATA => {
            at.string("name")?;
            at.string_map("metadata")?;
        }
        op::METADATA_INDEX => {
            at.skip(16, "offset and length")?;
            at.string("name")?;
        }
        _ => {}
    }
    Ok(())
}

fn record_name(opcode: u8) -> &'static str {
    match opcode {
        op::HEADER => "header",
        op::SCHEMA => "schema",
        op::CHANNEL => "channel",
        op::CHUNK => "chunk",
        op::MESSAGE_INDEX => "message index",
        op::CHUNK_INDEX => "chunk index",
        op::ATTACHMENT => "attachment",
        op::ATTACHMENT_INDEX => "attachment index",
        op::STATISTICS => "statistics",
        op::METADATA => "metadata",
        op::METADATA_INDEX => "metadata index",
        _ => "record",
    }
}

/// A cursor over one record's fields.
struct Fields<'a> {
    body: &'a [u8],
    at: usize,
    record: &'static str,
}

impl Fields<'_> {
    fn left(&self) -> usize {
        self.body.len() - self.at
    }

    fn skip(&mut self, len: usize, field: &str) -> Result<(), String> {
        if len > self.left() {
            return Err(format!(
                "the {} record ends inside its {field} ({} bytes left of the {} needed)",
                self.record,
                self.left(),
                len
            ));
        }
        self.at += len;
        Ok(())
    }

    fn prefix(&mut self, width: usize, field: &str) -> Result<u64, String> {
        let start = self.at;
        self.skip(width, field)?;
        let mut le = [0u8; 8];
        le[..width].copy_from_slice(&self.body[start..start + width]);
        Ok(u64::from_le_bytes(le))
    }

    /// A field of `width`-byte length prefix and that many bytes.
    fn prefixed(&mut self, width: usize, field: &str) -> Result<(), String> {
        let claimed = self.prefix(width, field)?;
        match usize::try_from(claimed) {
            Ok(len) if len <= self.left() => {
                self.at += len;
                Ok(())
            }
            _ => Err(format!(
                "the {} record's {field} claims {claimed} bytes and only {} are left in it",
                self.record,
                self.left()
            )),
        }
    }

    fn string(&mut self, field: &str) -> Result<(), String> {
        self.prefixed(4, field)
    }

    fn bytes_u32(&mut self, field: &str) -> Result<(), String> {
        self.prefixed(4, field)
    }

    fn bytes_u64(&mut self, field: &str) -> Result<(), String> {
        self.prefixed(8, field)
    }

    /// A map of strings to strings: a byte length, then keys and values, each a string that
    /// must end inside the map.
    fn string_map(&mut self, field: &str) -> Result<(), String> {
        let start = self.at;
        self.bytes_u32(field)?;
        let end = self.at;
        let mut entries = Fields {
            body: &self.body[..end],
            at: start + 4,
            record: self.record,
        };
        while entries.at < end {
            entries.string(field)?;
            entries.string(field)?;
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn string(s: &str) -> Vec<u8> {
        let mut out = (s.len() as u32).to_le_bytes().to_vec();
        out.extend_from_slice(s.as_bytes());
        out
    }

    #[test]
    fn well_formed_records_pass() {
        let header = [string("surgnav"), string("surgnav 0.1")].concat();
        assert_eq!(check(op::HEADER, &header), Ok(()));
        let map = [string("k"), string("v")].concat();
        let channel = [
            vec![1, 0, 1, 0],
            string("/frames"),
            string("protobuf"),
            (map.len() as u32).to_le_bytes().to_vec(),
            map,
        ]
        .concat();
        assert_eq!(check(op::CHANNEL, &channel), Ok(()));
        let attachment = [
            vec![0; 16],
            string("a.bin"),
            string("application/octet-stream"),
            3u64.to_le_bytes().to_vec(),
            vec![1, 2, 3],
            vec![0; 4],
        ]
        .concat();
        assert_eq!(check(op::ATTACHMENT, &attachment), Ok(()));
    }

    #[test]
    fn a_length_prefix_past_the_record_s_end_is_named() {
        // The fuzzer's finding: a header whose profile claims 4 GB.
        let header = [0xf2, 0xf2, 0xf2, 0xf2, b'x'];
        let error = check(op::HEADER, &header).unwrap_err();
        assert!(
            error.contains("header record's profile claims 4076008178 bytes"),
            "{error}"
        );
        let map = [string("key"), vec![0xff, 0xff, 0xff, 0x7f]].concat();
        let metadata = [string("m"), (map.len() as u32).to_le_bytes().to_vec(), map].concat();
        let error = check(op::METADATA, &metadata).unwrap_err();
        assert!(
            error.contains("metadata record's metadata claims"),
            "{error}"
        );
    }

    #[test]
    fn a_record_that_ends_inside_a_fixed_field_is_refused() {
        // An attachment without its CRC: the crate's own parser would slice past the end.
        let attachment = [
            vec![0; 16],
            string("a"),
            string("b"),
            0u64.to_le_bytes().to_vec(),
            vec![0; 2],
        ]
        .concat();
        let error = check(op::ATTACHMENT, &attachment).unwrap_err();
        assert!(error.contains("ends inside its CRC"), "{error}");
        assert!(check(op::METADATA_INDEX, &[0; 10]).is_err());
    }

    #[test]
    fn a_map_entry_may_not_run_past_the_map() {
        // The map says 9 bytes; its key's string runs to 12.
        let entries = [string("abcdefgh"), string("")].concat();
        let metadata = [string("m"), 9u32.to_le_bytes().to_vec(), entries].concat();
        assert!(check(op::METADATA, &metadata).is_err());
    }
}
