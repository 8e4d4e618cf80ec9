//! Field-by-field comparison of two messages.
//!
//! Values are compared as the JSON they are recorded as, member by member in
//! the order the types declare their fields, so a field added to a type later
//! is compared without anyone listing it. A [`Rule`] per field says how:
//! exactly, within a tolerance, by presence only, or not at all.
//!
//! ```
//! use cleartrace_schemas::fields::{first_difference, Rule, Tree};
//! use cleartrace_schemas::Pose3;
//!
//! let a = Tree::of(&Pose3::from_translation(0.1, 0.0, 0.0)).unwrap();
//! let b = Tree::of(&Pose3::from_translation(0.1, 0.01, 0.0)).unwrap();
//! let rules = |field: &str| {
//!     if field.ends_with("translation_m") {
//!         Rule::Distance { tolerance_m: 1e-6 }
//!     } else {
//!         Rule::Exact
//!     }
//! };
//! let d = first_difference("pose", &a, &b, &rules).unwrap();
//! assert_eq!(d.path, "pose.translation_m");
//! assert_eq!(d.unit, Some("mm"));
//! assert!((d.difference.unwrap() - 10.0).abs() < 1e-9);
//! ```

use std::fmt;

use serde::de::{Deserializer, MapAccess, SeqAccess, Visitor};
use serde::ser::{SerializeMap, SerializeSeq, Serializer};
use serde::{Deserialize, Serialize};

/// A JSON value that keeps object members in the order they were written
/// (`serde_json::Value` sorts them by name).
#[derive(Debug, Clone, PartialEq)]
pub enum Tree {
    Null,
    Bool(bool),
    Number(serde_json::Number),
    String(String),
    Array(Vec<Tree>),
    Object(Vec<(String, Tree)>),
}

impl Tree {
    /// The JSON a value is recorded as.
    pub fn of<T: Serialize + ?Sized>(value: &T) -> Result<Tree, serde_json::Error> {
        Tree::parse(&serde_json::to_vec(value)?)
    }

    pub fn parse(json: &[u8]) -> Result<Tree, serde_json::Error> {
        serde_json::from_slice(json)
    }

    pub fn as_f64(&self) -> Option<f64> {
        match self {
            Tree::Number(n) => n.as_f64(),
            _ => None,
        }
    }

    /// The member `key` of an object.
    pub fn get(&self, key: &str) -> Option<&Tree> {
        match self {
            Tree::Object(m) => m.iter().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }

    /// The member `key` of an object, mutably.
    pub fn get_mut(&mut self, key: &str) -> Option<&mut Tree> {
        match self {
            Tree::Object(m) => m.iter_mut().find(|(k, _)| k == key).map(|(_, v)| v),
            _ => None,
        }
    }

    /// Compact JSON, members in order; strings of more than `max_chars`
    /// characters are cut with an ellipsis.
    pub fn show(&self, max_chars: usize) -> String {
        let text = serde_json::to_string(self).unwrap_or_default();
        if text.chars().count() <= max_chars {
            return text;
        }
        let cut: String = text.chars().take(max_chars).collect();
        format!("{cut}...")
    }
}

impl Serialize for Tree {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        match self {
            Tree::Null => s.serialize_unit(),
            Tree::Bool(b) => s.serialize_bool(*b),
            Tree::Number(n) => n.serialize(s),
            Tree::String(t) => s.serialize_str(t),
            Tree::Array(items) => {
                let mut seq = s.serialize_seq(Some(items.len()))?;
                for i in items {
                    seq.serialize_element(i)?;
                }
                seq.end()
            }
            Tree::Object(members) => {
                let mut map = s.serialize_map(Some(members.len()))?;
                for (k, v) in members {
                    map.serialize_entry(k, v)?;
                }
                map.end()
            }
        }
    }
}

impl<'de> Deserialize<'de> for Tree {
    fn deserialize<D: Deserializer<'de>>(d: D) -> Result<Tree, D::Error> {
        struct V;
        impl<'de> Visitor<'de> for V {
            type Value = Tree;
            fn expecting(&self, f: &mut fmt::Formatter) -> fmt::Result {
                f.write_str("a JSON value")
            }
            fn visit_bool<E>(self, b: bool) -> Result<Tree, E> {
                Ok(Tree::Bool(b))
            }
            fn visit_i64<E>(self, n: i64) -> Result<Tree, E> {
                Ok(Tree::Number(n.into()))
            }
            fn visit_u64<E>(self, n: u64) -> Result<Tree, E> {
                Ok(Tree::Number(n.into()))
            }
            fn visit_f64<E>(self, n: f64) -> Result<Tree, E> {
                Ok(serde_json::Number::from_f64(n).map_or(Tree::Null, Tree::Number))
            }
            fn visit_str<E>(self, t: &str) -> Result<Tree, E> {
                Ok(Tree::String(t.to_string()))
            }
            fn visit_string<E>(self, t: String) -> Result<Tree, E> {
                Ok(Tree::String(t))
            }
            fn visit_unit<E>(self) -> Result<Tree, E> {
                Ok(Tree::Null)
            }
            fn visit_none<E>(self) -> Result<Tree, E> {
                Ok(Tree::Null)
            }
            fn visit_some<D: Deserializer<'de>>(self, d: D) -> Result<Tree, D::Error> {
                Tree::deserialize(d)
            }
            fn visit_seq<A: SeqAccess<'de>>(self, mut seq: A) -> Result<Tree, A::Error> {
                let mut items = Vec::with_capacity(seq.size_hint().unwrap_or(0).min(4096));
                while let Some(i) = seq.next_element()? {
                    items.push(i);
                }
                Ok(Tree::Array(items))
            }
            fn visit_map<A: MapAccess<'de>>(self, mut map: A) -> Result<Tree, A::Error> {
                let mut members = Vec::new();
                while let Some((k, v)) = map.next_entry::<String, Tree>()? {
                    members.push((k, v));
                }
                Ok(Tree::Object(members))
            }
        }
        d.deserialize_any(V)
    }
}

/// How one field is compared. Array elements take their array's rule;
/// every object member gets its own.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Rule {
    /// Equal JSON.
    Exact,
    /// Not compared.
    Skip,
    /// Only whether the value is present (not `null` or absent).
    Presence,
    /// Lengths in metres (a number, or every number of an array) within `tolerance_m`; reported in mm.
    Metres { tolerance_m: f64 },
    /// Angles in radians (a number, or every number of an array) within `tolerance_rad`; reported in mrad.
    Radians { tolerance_rad: f64 },
    /// A translation `[x, y, z]` in metres, by the distance between the points; reported in mm.
    Distance { tolerance_m: f64 },
    /// A unit quaternion `[x, y, z, w]`, by the angle between the rotations
    /// (`q` and `-q` are the same rotation); reported in mrad.
    Rotation { tolerance_rad: f64 },
}

/// One field that differs.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Difference {
    /// Where, with indices: `trajectory.samples[250].q_rad[0]`.
    pub path: String,
    /// The same with every index written `[]`: the field as the schema names it.
    pub field: String,
    pub left: Tree,
    pub right: Tree,
    /// How far apart two numbers are, in `unit` when the field has one.
    pub difference: Option<f64>,
    /// The tolerance of the field, in `unit`; 0 for exact numbers.
    pub tolerance: Option<f64>,
    /// `mm` or `mrad`.
    pub unit: Option<&'static str>,
    /// The arrays at `path` have different lengths (`left` and `right` are the lengths).
    pub length_mismatch: bool,
}

/// The first field, in declaration order, at which `left` and `right` differ.
/// `root` names the message (`trajectory`); `rules` is asked once per object
/// member with its field path (`trajectory.samples[].q_rad`).
pub fn first_difference(
    root: &str,
    left: &Tree,
    right: &Tree,
    rules: &dyn Fn(&str) -> Rule,
) -> Option<Difference> {
    let mut found = None;
    walk(root, left, right, rules, &mut |d| {
        found = Some(d);
        false
    });
    found
}

/// Every field at which `left` and `right` differ, up to `limit`.
pub fn differences(
    root: &str,
    left: &Tree,
    right: &Tree,
    rules: &dyn Fn(&str) -> Rule,
    limit: usize,
) -> Vec<Difference> {
    let mut out = Vec::new();
    if limit == 0 {
        return out;
    }
    walk(root, left, right, rules, &mut |d| {
        out.push(d);
        out.len() < limit
    });
    out
}

/// Every leaf field path of a value (objects by member, arrays by element):
/// what [`first_difference`] can name.
pub fn leaf_paths(root: &str, value: &Tree) -> Vec<String> {
    fn go(path: &mut String, v: &Tree, out: &mut Vec<String>) {
        match v {
            Tree::Array(items) if !items.is_empty() => {
                for (i, x) in items.iter().enumerate() {
                    let len = path.len();
                    push_index(path, i);
                    go(path, x, out);
                    path.truncate(len);
                }
            }
            Tree::Object(members) if !members.is_empty() => {
                for (k, x) in members {
                    let len = path.len();
                    push_key(path, k);
                    go(path, x, out);
                    path.truncate(len);
                }
            }
            _ => out.push(path.clone()),
        }
    }
    let mut out = Vec::new();
    go(&mut root.to_string(), value, &mut out);
    out
}

/// `.key` for names, `["key"]` for anything else (map keys with dots).
pub fn push_key(path: &mut String, key: &str) {
    let plain = !key.is_empty()
        && key
            .bytes()
            .all(|b| b.is_ascii_lowercase() || b.is_ascii_digit() || b == b'_');
    if plain {
        path.push('.');
        path.push_str(key);
    } else {
        path.push('[');
        path.push_str(&serde_json::to_string(key).unwrap_or_default());
        path.push(']');
    }
}

fn push_index(path: &mut String, i: usize) {
    use std::fmt::Write;
    let _ = write!(path, "[{i}]");
}

struct Walk<'a> {
    path: String,
    field: String,
    rules: &'a dyn Fn(&str) -> Rule,
    emit: &'a mut dyn FnMut(Difference) -> bool,
}

fn walk(
    root: &str,
    left: &Tree,
    right: &Tree,
    rules: &dyn Fn(&str) -> Rule,
    emit: &mut dyn FnMut(Difference) -> bool,
) {
    let mut w = Walk {
        path: root.to_string(),
        field: root.to_string(),
        rules,
        emit,
    };
    let rule = (w.rules)(root);
    w.node(left, right, rule);
}

static NULL: Tree = Tree::Null;

impl Walk<'_> {
    /// Returns false when the caller should stop.
    fn node(&mut self, a: &Tree, b: &Tree, rule: Rule) -> bool {
        match rule {
            Rule::Skip => true,
            Rule::Presence => {
                if (*a == Tree::Null) != (*b == Tree::Null) {
                    return self.report(a, b, None, None, None);
                }
                true
            }
            Rule::Distance { tolerance_m } => match (vector(a), vector(b)) {
                (Some(x), Some(y)) if x.len() == y.len() => {
                    let d = x
                        .iter()
                        .zip(&y)
                        .map(|(p, q)| (p - q) * (p - q))
                        .sum::<f64>()
                        .sqrt();
                    if exceeds(d, tolerance_m) {
                        return self.report(
                            a,
                            b,
                            Some(d * 1e3),
                            Some(tolerance_m * 1e3),
                            Some("mm"),
                        );
                    }
                    true
                }
                _ => self.node(a, b, Rule::Exact),
            },
            Rule::Rotation { tolerance_rad } => match (vector(a), vector(b)) {
                (Some(x), Some(y)) if x.len() == 4 && y.len() == 4 => {
                    let angle = rotation_angle(&x, &y);
                    if exceeds(angle, tolerance_rad) {
                        return self.report(
                            a,
                            b,
                            Some(angle * 1e3),
                            Some(tolerance_rad * 1e3),
                            Some("mrad"),
                        );
                    }
                    true
                }
                _ => self.node(a, b, Rule::Exact),
            },
            _ => match (a, b) {
                (Tree::Object(ma), Tree::Object(mb)) => self.object(ma, mb),
                (Tree::Array(xa), Tree::Array(xb)) => {
                    for (i, (x, y)) in xa.iter().zip(xb).enumerate() {
                        let (pl, fl) = (self.path.len(), self.field.len());
                        push_index(&mut self.path, i);
                        self.field.push_str("[]");
                        let go_on = self.node(x, y, rule);
                        self.path.truncate(pl);
                        self.field.truncate(fl);
                        if !go_on {
                            return false;
                        }
                    }
                    if xa.len() != xb.len() {
                        let (la, lb) = (xa.len() as u64, xb.len() as u64);
                        return self.emit_diff(Difference {
                            path: self.path.clone(),
                            field: self.field.clone(),
                            left: Tree::Number(la.into()),
                            right: Tree::Number(lb.into()),
                            difference: Some((la as f64 - lb as f64).abs()),
                            tolerance: Some(0.0),
                            unit: None,
                            length_mismatch: true,
                        });
                    }
                    true
                }
                (Tree::Number(x), Tree::Number(y)) => {
                    let (fx, fy) = (
                        x.as_f64().unwrap_or(f64::NAN),
                        y.as_f64().unwrap_or(f64::NAN),
                    );
                    let d = (fx - fy).abs();
                    match rule {
                        Rule::Metres { tolerance_m } if exceeds(d, tolerance_m) => {
                            self.report(a, b, Some(d * 1e3), Some(tolerance_m * 1e3), Some("mm"))
                        }
                        Rule::Radians { tolerance_rad } if exceeds(d, tolerance_rad) => self
                            .report(a, b, Some(d * 1e3), Some(tolerance_rad * 1e3), Some("mrad")),
                        Rule::Metres { .. } | Rule::Radians { .. } => true,
                        _ if x != y => self.report(a, b, Some(d), Some(0.0), None),
                        _ => true,
                    }
                }
                _ if a == b => true,
                _ => self.report(a, b, None, None, None),
            },
        }
    }

    fn object(&mut self, ma: &[(String, Tree)], mb: &[(String, Tree)]) -> bool {
        let only_right = mb
            .iter()
            .filter(|(k, _)| !ma.iter().any(|(ka, _)| ka == k))
            .map(|(k, v)| (k, &NULL, v));
        let members = ma
            .iter()
            .map(|(k, va)| {
                let vb = mb.iter().find(|(kb, _)| kb == k).map_or(&NULL, |(_, v)| v);
                (k, va, vb)
            })
            .chain(only_right);
        for (k, va, vb) in members {
            let (pl, fl) = (self.path.len(), self.field.len());
            push_key(&mut self.path, k);
            push_key(&mut self.field, k);
            let rule = (self.rules)(&self.field);
            let go_on = self.node(va, vb, rule);
            self.path.truncate(pl);
            self.field.truncate(fl);
            if !go_on {
                return false;
            }
        }
        true
    }

    fn report(
        &mut self,
        a: &Tree,
        b: &Tree,
        difference: Option<f64>,
        tolerance: Option<f64>,
        unit: Option<&'static str>,
    ) -> bool {
        self.emit_diff(Difference {
            path: self.path.clone(),
            field: self.field.clone(),
            left: a.clone(),
            right: b.clone(),
            difference,
            tolerance,
            unit,
            length_mismatch: false,
        })
    }

    fn emit_diff(&mut self, d: Difference) -> bool {
        (self.emit)(d)
    }
}

/// Beyond the tolerance, or not a number.
fn exceeds(d: f64, tolerance: f64) -> bool {
    d.is_nan() || d > tolerance
}

fn vector(t: &Tree) -> Option<Vec<f64>> {
    match t {
        Tree::Array(items) => items.iter().map(Tree::as_f64).collect(),
        _ => None,
    }
}

/// The angle between two rotations given as quaternions, in radians:
/// `4 atan2(|a - b|, |a + b|)` of the normalised, same-hemisphere pair (the
/// quaternions are half the rotation angle apart, and the atan2 gives half
/// of that), which stays accurate for tiny angles (unlike `acos` of the dot).
fn rotation_angle(a: &[f64], b: &[f64]) -> f64 {
    let norm = |q: &[f64]| q.iter().map(|x| x * x).sum::<f64>().sqrt();
    let (na, nb) = (norm(a), norm(b));
    if !(na > 0.0 && nb > 0.0) {
        return f64::INFINITY;
    }
    let dot: f64 = a.iter().zip(b).map(|(x, y)| x * y).sum();
    let sign = if dot < 0.0 { -1.0 } else { 1.0 };
    let (mut diff, mut sum) = (0.0, 0.0);
    for (x, y) in a.iter().zip(b) {
        let (x, y) = (x / na, sign * y / nb);
        diff += (x - y) * (x - y);
        sum += (x + y) * (x + y);
    }
    4.0 * diff.sqrt().atan2(sum.sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn t(json: &str) -> Tree {
        Tree::parse(json.as_bytes()).unwrap()
    }

    #[test]
    fn members_keep_their_order_and_round_trip() {
        let text = r#"{"z":1,"a":[1.5,"x",null,true],"m":{"b":2,"a":-3}}"#;
        let tree = t(text);
        assert_eq!(serde_json::to_string(&tree).unwrap(), text);
        assert_eq!(
            leaf_paths("r", &tree),
            ["r.z", "r.a[0]", "r.a[1]", "r.a[2]", "r.a[3]", "r.m.b", "r.m.a"]
        );
    }

    #[test]
    fn the_first_difference_is_named_by_path_and_field() {
        let a = t(r#"{"samples":[{"q_rad":[0.1,0.2]},{"q_rad":[0.1,0.2]}]}"#);
        let b = t(r#"{"samples":[{"q_rad":[0.1,0.2]},{"q_rad":[0.1,0.25]}]}"#);
        let rules = |f: &str| {
            if f.ends_with("_rad") {
                Rule::Radians {
                    tolerance_rad: 1e-6,
                }
            } else {
                Rule::Exact
            }
        };
        let d = first_difference("trajectory", &a, &b, &rules).unwrap();
        assert_eq!(d.path, "trajectory.samples[1].q_rad[1]");
        assert_eq!(d.field, "trajectory.samples[].q_rad[]");
        assert_eq!((d.unit, d.tolerance), (Some("mrad"), Some(1e-3)));
        assert!((d.difference.unwrap() - 50.0).abs() < 1e-9);
    }

    #[test]
    fn tolerances_skips_presence_and_lengths() {
        let rules = |f: &str| match f {
            "r.x_m" => Rule::Metres { tolerance_m: 1e-6 },
            "r.skip" => Rule::Skip,
            "r.err" => Rule::Presence,
            _ => Rule::Exact,
        };
        let a = t(r#"{"x_m":1.0,"skip":1,"err":"a","v":[1,2]}"#);
        let b = t(r#"{"x_m":1.0000005,"skip":2,"err":"b","v":[1,2]}"#);
        assert_eq!(first_difference("r", &a, &b, &rules), None);
        let c = t(r#"{"x_m":1.0,"skip":1,"err":"a","v":[1,2,3]}"#);
        let d = first_difference("r", &a, &c, &rules).unwrap();
        assert!(d.length_mismatch && d.path == "r.v", "{d:?}");
        let e = t(r#"{"x_m":1.0,"skip":1,"v":[1,2]}"#);
        assert_eq!(first_difference("r", &a, &e, &rules).unwrap().path, "r.err");
        let f = t(r#"{"x_m":1.0,"skip":1,"err":"a","v":[1,2],"new":0}"#);
        let d = first_difference("r", &a, &f, &rules).unwrap();
        assert_eq!((d.path.as_str(), &d.left), ("r.new", &Tree::Null));
        assert_eq!(differences("r", &a, &t("{}"), &rules, 10).len(), 3);
    }

    #[test]
    fn rotations_compare_by_angle_and_ignore_the_sign() {
        let rules = |_: &str| Rule::Rotation {
            tolerance_rad: 1e-6,
        };
        let half = 0.25f64; // yaw 0.5 rad: (0, 0, sin 0.25, cos 0.25)
        let q = |s: f64, yaw_half: f64| {
            Tree::of(&[0.0, 0.0, s * yaw_half.sin(), s * yaw_half.cos()]).unwrap()
        };
        assert_eq!(
            first_difference("q", &q(1.0, half), &q(-1.0, half), &rules),
            None
        );
        let d = first_difference("q", &q(1.0, 0.0), &q(1.0, half), &rules).unwrap();
        assert!((d.difference.unwrap() - 500.0).abs() < 1e-6, "{d:?}");
        // 0.2 µrad: under the tolerance, yet resolved.
        assert_eq!(
            first_difference("q", &q(1.0, 0.0), &q(1.0, 1e-7), &rules),
            None
        );
        let fine = |_: &str| Rule::Rotation {
            tolerance_rad: 1e-9,
        };
        let tiny = first_difference("q", &q(1.0, 0.0), &q(1.0, 1e-7), &fine).unwrap();
        assert!((tiny.difference.unwrap() - 2e-4).abs() < 1e-9, "{tiny:?}");
    }

    #[test]
    fn map_keys_with_dots_are_bracketed() {
        let mut p = "header.settings".to_string();
        push_key(&mut p, "sim.dt_s");
        assert_eq!(p, r#"header.settings["sim.dt_s"]"#);
    }
}
