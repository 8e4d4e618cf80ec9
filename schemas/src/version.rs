use std::fmt;
use std::str::FromStr;

use schemars::JsonSchema;
use serde::{Deserialize, Deserializer, Serialize, Serializer};

/// The episode format version written by this build.
///
/// A reader accepts files of the same major version and any minor version
/// (fields added in a newer minor are ignored); it refuses a newer major.
pub const FORMAT_VERSION: FormatVersion = FormatVersion { major: 1, minor: 6 };

/// The last format version that came with a change of the simulation (1.2
/// changed only the trajectory's encoding, 1.3 only what a boundary
/// recording can say; 1.4 changed the grasp's close; 1.5 caught objects
/// falling off the table on a floor; 1.6 pinches a low target with the
/// fingertips): episodes simulated before it are not expected to replay
/// identically.
pub const SIMULATION_CHANGED: FormatVersion = FormatVersion { major: 1, minor: 6 };

/// `MAJOR.MINOR`, serialised as a string such as `"1.0"`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub struct FormatVersion {
    pub major: u16,
    pub minor: u16,
}

/// Why a file's format version cannot be read by this build.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum VersionError {
    Malformed(String),
    NewerMajor {
        found: FormatVersion,
        supported: FormatVersion,
    },
    OlderMajor {
        found: FormatVersion,
        supported: FormatVersion,
    },
}

impl fmt::Display for VersionError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            VersionError::Malformed(s) => write!(f, "format version {s:?} is not MAJOR.MINOR"),
            VersionError::NewerMajor { found, supported } => write!(
                f,
                "format version {found} is newer than this build supports ({supported}); upgrade cleartrace to read it"
            ),
            VersionError::OlderMajor { found, supported } => write!(
                f,
                "format version {found} predates this build's major version {}; it cannot be read",
                supported.major
            ),
        }
    }
}

impl std::error::Error for VersionError {}

impl FormatVersion {
    /// Whether this build can read a file written with `self`.
    pub fn check_readable(self) -> Result<(), VersionError> {
        use std::cmp::Ordering;
        match self.major.cmp(&FORMAT_VERSION.major) {
            Ordering::Equal => Ok(()),
            Ordering::Greater => Err(VersionError::NewerMajor {
                found: self,
                supported: FORMAT_VERSION,
            }),
            Ordering::Less => Err(VersionError::OlderMajor {
                found: self,
                supported: FORMAT_VERSION,
            }),
        }
    }
}

impl fmt::Display for FormatVersion {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}.{}", self.major, self.minor)
    }
}

impl FromStr for FormatVersion {
    type Err = VersionError;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let bad = || VersionError::Malformed(s.chars().take(32).collect());
        let (major, minor) = s.split_once('.').ok_or_else(bad)?;
        Ok(FormatVersion {
            major: major.parse().map_err(|_| bad())?,
            minor: minor.parse().map_err(|_| bad())?,
        })
    }
}

impl Serialize for FormatVersion {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        s.collect_str(self)
    }
}

impl<'de> Deserialize<'de> for FormatVersion {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let s = String::deserialize(d)?;
        s.parse().map_err(serde::de::Error::custom)
    }
}

impl JsonSchema for FormatVersion {
    fn schema_name() -> std::borrow::Cow<'static, str> {
        "FormatVersion".into()
    }
    fn json_schema(_: &mut schemars::SchemaGenerator) -> schemars::Schema {
        schemars::json_schema!({
            "type": "string",
            "pattern": "^[0-9]+\\.[0-9]+$",
            "description": "Episode format version, MAJOR.MINOR."
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn versions_parse_and_gate() {
        let v: FormatVersion = "1.7".parse().unwrap();
        assert_eq!(v, FormatVersion { major: 1, minor: 7 });
        assert!(v.check_readable().is_ok());
        let newer: FormatVersion = "2.0".parse().unwrap();
        let err = newer.check_readable().unwrap_err().to_string();
        assert!(err.contains("2.0 is newer"), "{err}");
        assert!("1".parse::<FormatVersion>().is_err());
        assert!("a.b".parse::<FormatVersion>().is_err());
    }
}
