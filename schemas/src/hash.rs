use schemars::JsonSchema;
use serde::{Deserialize, Serialize};
use sha2::{Digest as _, Sha256};

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    let out = Sha256::digest(bytes);
    let mut s = String::with_capacity(64);
    for b in out {
        s.push(char::from(b"0123456789abcdef"[usize::from(b >> 4)]));
        s.push(char::from(b"0123456789abcdef"[usize::from(b & 15)]));
    }
    s
}

/// A 64-bit physics-state digest, serialised as 16 lower-case hex digits so
/// that it survives JSON readers that hold numbers as doubles.
#[derive(
    Debug,
    Clone,
    Copy,
    PartialEq,
    Eq,
    PartialOrd,
    Ord,
    Hash,
    Default,
    Serialize,
    Deserialize,
    JsonSchema,
)]
#[serde(try_from = "String", into = "String")]
#[schemars(with = "DigestSchema")]
pub struct Digest(pub u64);

#[derive(JsonSchema)]
#[schemars(transparent)]
#[allow(dead_code)]
struct DigestSchema(#[schemars(regex(pattern = r"^[0-9a-f]{16}$"))] String);

impl TryFrom<String> for Digest {
    type Error = String;
    fn try_from(s: String) -> Result<Self, Self::Error> {
        if s.len() != 16 {
            return Err(format!("digest {s:?} is not 16 hex digits"));
        }
        u64::from_str_radix(&s, 16)
            .map(Digest)
            .map_err(|_| format!("digest {s:?} is not 16 hex digits"))
    }
}

impl From<Digest> for String {
    fn from(d: Digest) -> String {
        format!("{:016x}", d.0)
    }
}

impl std::fmt::Display for Digest {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{:016x}", self.0)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sha256_known_value() {
        assert_eq!(
            sha256_hex(b"abc"),
            "ba7816bf8f01cfea414140de5dae2223b00361a396177a9cb410ff61f20015ad"
        );
    }

    #[test]
    fn digest_round_trips_as_hex() {
        let d = Digest(0xdead_beef_0000_0001);
        let json = serde_json::to_string(&d).unwrap();
        assert_eq!(json, "\"deadbeef00000001\"");
        assert_eq!(serde_json::from_str::<Digest>(&json).unwrap(), d);
        assert!(serde_json::from_str::<Digest>("\"xyz\"").is_err());
    }
}
