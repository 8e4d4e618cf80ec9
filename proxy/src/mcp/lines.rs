//! Newline-delimited JSON-RPC framing, for the recorder's copy of the
//! traffic only: the bytes themselves are forwarded as they arrive.

/// A complete line (without its `\n`), or one that was too long to keep.
#[derive(Debug, PartialEq, Eq)]
pub(crate) enum Line {
    Complete(Vec<u8>),
    TooLong { bytes: usize },
}

/// Splits a byte stream into lines, holding at most `max_bytes` of one line.
pub(crate) struct LineSplitter {
    buf: Vec<u8>,
    max_bytes: usize,
    dropped: usize,
}

impl LineSplitter {
    pub(crate) fn new(max_bytes: usize) -> LineSplitter {
        LineSplitter {
            buf: Vec::new(),
            max_bytes,
            dropped: 0,
        }
    }

    /// Feeds `chunk`; returns the lines it completed, in order.
    pub(crate) fn push(&mut self, mut chunk: &[u8]) -> Vec<Line> {
        let mut out = Vec::new();
        while let Some(i) = chunk.iter().position(|&b| b == b'\n') {
            self.take(&chunk[..i]);
            out.push(self.end_line());
            chunk = &chunk[i + 1..];
        }
        self.take(chunk);
        out
    }

    /// The unterminated last line at the end of the stream, if any.
    pub(crate) fn finish(&mut self) -> Option<Line> {
        (!self.buf.is_empty() || self.dropped > 0).then(|| self.end_line())
    }

    fn take(&mut self, part: &[u8]) {
        if self.dropped > 0 || self.buf.len() + part.len() > self.max_bytes {
            self.dropped += self.buf.len() + part.len();
            self.buf = Vec::new();
        } else {
            self.buf.extend_from_slice(part);
        }
    }

    fn end_line(&mut self) -> Line {
        let line = if self.dropped > 0 {
            Line::TooLong {
                bytes: self.dropped,
            }
        } else {
            Line::Complete(std::mem::take(&mut self.buf))
        };
        self.dropped = 0;
        line
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn lines_split_across_chunks_and_long_lines_are_dropped() {
        let mut s = LineSplitter::new(8);
        assert_eq!(s.push(b"ab"), vec![]);
        assert_eq!(
            s.push(b"c\nde\n\nf"),
            vec![
                Line::Complete(b"abc".to_vec()),
                Line::Complete(b"de".to_vec()),
                Line::Complete(Vec::new())
            ]
        );
        assert_eq!(s.push(b"0123456789"), vec![]);
        assert_eq!(
            s.push(b"\nok\n"),
            vec![Line::TooLong { bytes: 11 }, Line::Complete(b"ok".to_vec())]
        );
        assert_eq!(s.push(b"tail"), vec![]);
        assert_eq!(s.finish(), Some(Line::Complete(b"tail".to_vec())));
        assert_eq!(s.finish(), None);
    }
}
