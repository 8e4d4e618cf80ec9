//! `--shard I/N`: a deterministic partition of work by identity.

use std::fmt;
use std::str::FromStr;

/// Shard `index` of `count` (0-based: `0/3`, `1/3`, `2/3`). An item belongs
/// to the shard its key hashes to, so adding items does not move the
/// others, and every machine agrees on the partition.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Shard {
    pub index: u32,
    pub count: u32,
}

impl Shard {
    /// Whether the item named `key` (a scene id, a file name) is this shard's.
    pub fn contains(&self, key: &str) -> bool {
        let h = crate::sha256_hex(key.as_bytes());
        let n = u64::from_str_radix(&h[..16], 16).unwrap_or(0);
        n % u64::from(self.count) == u64::from(self.index)
    }
}

/// A `--shard` that is not `I/N` with `0 <= I < N`.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("--shard {0:?}: expected I/N with 0 <= I < N, for example 0/4")]
pub struct ShardError(pub String);

impl FromStr for Shard {
    type Err = ShardError;
    fn from_str(s: &str) -> Result<Shard, ShardError> {
        let bad = || ShardError(s.to_string());
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let (index, count): (u32, u32) = (
            i.trim().parse().map_err(|_| bad())?,
            n.trim().parse().map_err(|_| bad())?,
        );
        if count == 0 || index >= count {
            return Err(bad());
        }
        Ok(Shard { index, count })
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shards_partition_every_key_once() {
        let keys: Vec<String> = (0..300)
            .map(|i| format!("mug-l{}-{i:02}", i % 3 + 1))
            .collect();
        let shards: Vec<Shard> = (0..4).map(|i| format!("{i}/4").parse().unwrap()).collect();
        for k in &keys {
            assert_eq!(shards.iter().filter(|s| s.contains(k)).count(), 1, "{k}");
        }
        // Roughly even.
        for s in &shards {
            let n = keys.iter().filter(|k| s.contains(k)).count();
            assert!((40..=110).contains(&n), "{s}: {n}");
        }
        assert!("3/3".parse::<Shard>().is_err());
        assert!("1/0".parse::<Shard>().is_err());
        assert!("a/b".parse::<Shard>().is_err());
        assert_eq!("2/5".parse::<Shard>().unwrap().to_string(), "2/5");
    }
}
