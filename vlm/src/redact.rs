//! Secrets out of every text that is recorded or printed: a server may echo
//! the request's `Authorization` header in its error body.

/// What a secret is replaced with.
pub const REDACTED: &str = "[REDACTED]";

/// `text` with `secret` (when given and not trivially short) and every
/// token shaped like a credential removed: what follows `Bearer `, and
/// `sk-...`-style keys.
pub fn redact(text: &str, secret: Option<&str>) -> String {
    let mut out = match secret {
        Some(s) if s.len() >= 4 => text.replace(s, REDACTED),
        _ => text.to_string(),
    };
    out = redact_after(&out, "bearer ");
    redact_prefixed(&out, &["sk-", "sk_", "key-", "hf_", "gsk_", "xai-"])
}

fn is_token_byte(b: u8) -> bool {
    b.is_ascii_alphanumeric() || matches!(b, b'-' | b'_' | b'.' | b'~' | b'+' | b'/' | b'=')
}

/// Replaces the token after every (ASCII case-insensitive) `marker`.
fn redact_after(text: &str, marker: &str) -> String {
    let lower = text.to_ascii_lowercase();
    let bytes = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    while let Some(found) = lower[i..].find(marker) {
        let start = i + found + marker.len();
        let mut end = start;
        while end < bytes.len() && is_token_byte(bytes[end]) {
            end += 1;
        }
        out.push_str(&text[i..start]);
        if end > start && &text[start..end] != REDACTED {
            out.push_str(REDACTED);
        } else {
            out.push_str(&text[start..end]);
        }
        i = end;
    }
    out.push_str(&text[i..]);
    out
}

/// Replaces tokens that start with one of `prefixes` and carry at least 12
/// more token characters, when they start a word.
fn redact_prefixed(text: &str, prefixes: &[&str]) -> String {
    let bytes = text.as_bytes();
    let mut out = String::with_capacity(text.len());
    let mut i = 0;
    let mut copied = 0;
    while i < bytes.len() {
        let at_word_start = i == 0 || !is_token_byte(bytes[i - 1]);
        if at_word_start {
            if let Some(p) = prefixes
                .iter()
                .find(|p| bytes[i..].starts_with(p.as_bytes()))
            {
                let mut end = i + p.len();
                while end < bytes.len() && is_token_byte(bytes[end]) {
                    end += 1;
                }
                if end - i - p.len() >= 12 {
                    out.push_str(&text[copied..i]);
                    out.push_str(REDACTED);
                    copied = end;
                    i = end;
                    continue;
                }
            }
        }
        i += 1;
    }
    out.push_str(&text[copied..]);
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_key_and_key_shaped_tokens_are_removed() {
        let t = redact(
            "HTTP 401: invalid header Authorization: Bearer my-secret-key-123 (key my-secret-key-123)",
            Some("my-secret-key-123"),
        );
        assert!(!t.contains("my-secret"), "{t}");
        assert_eq!(
            t,
            "HTTP 401: invalid header Authorization: Bearer [REDACTED] (key [REDACTED])"
        );
        let t = redact("bad key sk-proj-abcdefghijklmnop, bearer abc.def", None);
        assert_eq!(t, "bad key [REDACTED], bearer [REDACTED]");
    }

    #[test]
    fn ordinary_text_is_left_alone() {
        for t in [
            "connect to 127.0.0.1:80: refused",
            "task-oriented",
            "sk-short",
            "ask-me-anything-please-now",
        ] {
            assert_eq!(redact(t, None), t);
        }
        assert_eq!(redact("abc", Some("")), "abc");
        assert_eq!(redact("ünïcode Bearer", None), "ünïcode Bearer");
    }
}
