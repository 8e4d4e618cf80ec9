//! What a tool result shows: MCP image content, object poses (the FORMAT.md
//! object shape, or the shape an `--observe-map` file describes), the
//! target's lift and knocked-out objects. Only what is there is taken.

use std::collections::BTreeSet;
use std::path::Path;

use base64::Engine as _;
use cleartrace_schemas::reply::extract_json;
use cleartrace_schemas::{sha256_hex, DetectedObject, Image, ImageFormat, ObjectRole, Pose3};
use serde::Deserialize;
use serde_json::Value;

use crate::mcp::error::McpError;

/// The largest image taken from a tool result, in bytes.
const MAX_RESULT_IMAGE_BYTES: usize = 32 << 20;
/// Result texts shorter than this are not evidence of a join: "done" or
/// `{"success": true}` are what every session's tools return.
pub(crate) const MIN_EVIDENCE_TEXT: usize = 24;

/// What one tool result showed.
#[derive(Debug, Clone, Default)]
pub(crate) struct Seen {
    /// The result's images, in order, with their SHA-256.
    pub images: Vec<(String, Result<Image, String>)>,
    /// The result's text parts (and its structured content as JSON text).
    pub texts: Vec<String>,
    /// Object poses, when the result holds them.
    pub objects: Option<Vec<DetectedObject>>,
    /// The target's lift above its start, in metres, when the result says.
    pub target_lift_m: Option<f64>,
    pub knocked_out: Vec<String>,
}

impl Seen {
    /// What a join may look for in a request: image hashes and the texts
    /// long enough to tell one session from another.
    pub(crate) fn evidence(&self) -> Evidence {
        Evidence {
            images: self.images.iter().map(|(h, _)| h.clone()).collect(),
            texts: self
                .texts
                .iter()
                .map(|t| t.trim().to_string())
                .filter(|t| t.len() >= MIN_EVIDENCE_TEXT)
                .collect(),
        }
    }
}

/// The bytes of one tool result that a VLM request may carry.
#[derive(Debug, Clone, Default)]
pub(crate) struct Evidence {
    pub images: BTreeSet<String>,
    pub texts: Vec<String>,
}

impl Evidence {
    pub(crate) fn is_empty(&self) -> bool {
        self.images.is_empty() && self.texts.is_empty()
    }
}

/// Where the poses are in results of another shape: JSON pointers
/// (RFC 6901) into the result's JSON (`--observe-map FILE`).
#[derive(Debug, Clone, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ObserveMap {
    /// The array of objects.
    pub objects: String,
    /// In each object: its name.
    pub name: String,
    /// In each object: `[x, y, z]`.
    pub position: String,
    /// In each object: a quaternion; identity when absent.
    #[serde(default)]
    pub orientation: Option<String>,
    /// `xyzw` (default) or `wxyz`.
    #[serde(default = "xyzw")]
    pub orientation_order: String,
    /// `m` (default), `cm` or `mm`.
    #[serde(default = "metres")]
    pub position_unit: String,
    /// The name of the target (pointer into the whole result), if any.
    #[serde(default)]
    pub target: Option<String>,
}

fn xyzw() -> String {
    "xyzw".into()
}

fn metres() -> String {
    "m".into()
}

impl ObserveMap {
    /// Reads and checks a mapping file.
    pub fn read(path: &Path) -> Result<ObserveMap, McpError> {
        let bad = |message: String| McpError::ObserveMap {
            path: path.to_path_buf(),
            message,
        };
        let text = std::fs::read(path).map_err(|e| bad(e.to_string()))?;
        let m: ObserveMap = serde_json::from_slice(&text).map_err(|e| bad(e.to_string()))?;
        if !matches!(m.orientation_order.as_str(), "xyzw" | "wxyz") {
            return Err(bad(format!(
                "orientation_order {:?} is neither \"xyzw\" nor \"wxyz\"",
                m.orientation_order
            )));
        }
        if m.unit_m().is_none() {
            return Err(bad(format!(
                "position_unit {:?} is not one of \"m\", \"cm\", \"mm\"",
                m.position_unit
            )));
        }
        for p in [Some(&m.objects), Some(&m.name), Some(&m.position)]
            .into_iter()
            .chain([m.orientation.as_ref(), m.target.as_ref()])
            .flatten()
        {
            if !(p.is_empty() || p.starts_with('/')) {
                return Err(bad(format!(
                    "{p:?} is not a JSON pointer (it starts with /)"
                )));
            }
        }
        Ok(m)
    }

    fn unit_m(&self) -> Option<f64> {
        match self.position_unit.as_str() {
            "m" => Some(1.0),
            "cm" => Some(0.01),
            "mm" => Some(0.001),
            _ => None,
        }
    }

    fn objects_of(&self, v: &Value) -> Option<Vec<DetectedObject>> {
        let list = v.pointer(&self.objects)?.as_array()?;
        let target = self
            .target
            .as_deref()
            .and_then(|p| v.pointer(p))
            .and_then(Value::as_str);
        let unit = self.unit_m()?;
        let mut out = Vec::new();
        for o in list {
            let name = o.pointer(&self.name)?.as_str()?.to_string();
            let p = numbers::<3>(o.pointer(&self.position)?)?;
            let q = match &self.orientation {
                Some(ptr) => {
                    let q = numbers::<4>(o.pointer(ptr)?)?;
                    if self.orientation_order == "wxyz" {
                        [q[1], q[2], q[3], q[0]]
                    } else {
                        q
                    }
                }
                None => [0.0, 0.0, 0.0, 1.0],
            };
            let role = if target == Some(name.as_str()) {
                ObjectRole::Target
            } else {
                ObjectRole::Obstacle
            };
            out.push(object(
                name,
                role,
                [p[0] * unit, p[1] * unit, p[2] * unit],
                q,
            ));
        }
        Some(out)
    }
}

fn numbers<const N: usize>(v: &Value) -> Option<[f64; N]> {
    let a = v.as_array()?;
    if a.len() != N {
        return None;
    }
    let mut out = [0.0; N];
    for (o, x) in out.iter_mut().zip(a) {
        *o = x.as_f64().filter(|f| f.is_finite())?;
    }
    Some(out)
}

fn object(name: String, role: ObjectRole, t: [f64; 3], q: [f64; 4]) -> DetectedObject {
    DetectedObject {
        name,
        object_id: String::new(),
        role,
        world_from_object: Pose3 {
            translation_m: t,
            rotation_xyzw: q,
        },
        size_m: None,
    }
}

/// The FORMAT.md object shape, leniently: `object_id` and `role` may be
/// left out (an obstacle, no catalog id).
#[derive(Deserialize)]
struct LooseObject {
    name: String,
    #[serde(default)]
    object_id: String,
    #[serde(default)]
    role: Option<ObjectRole>,
    world_from_object: Pose3,
    #[serde(default)]
    size_m: Option<[f64; 3]>,
}

/// Objects in the FORMAT.md shape: `{"objects": [{"name", "world_from_object":
/// {"translation_m", "rotation_xyzw"}, ...}]}`.
fn convention_objects(v: &Value) -> Option<Vec<DetectedObject>> {
    let list = v.get("objects")?.as_array()?;
    let mut out = Vec::new();
    for o in list {
        let o: LooseObject = serde_json::from_value(o.clone()).ok()?;
        let finite = o
            .world_from_object
            .translation_m
            .iter()
            .chain(&o.world_from_object.rotation_xyzw)
            .all(|x| x.is_finite());
        if !finite {
            return None;
        }
        out.push(DetectedObject {
            name: o.name,
            object_id: o.object_id,
            role: o.role.unwrap_or(ObjectRole::Obstacle),
            world_from_object: o.world_from_object,
            size_m: o.size_m,
        });
    }
    Some(out)
}

/// The JSON values of a result: its structured content and every text
/// part that holds JSON.
pub(crate) fn json_values(result: &Value) -> Vec<Value> {
    let mut out = Vec::new();
    if let Some(s) = result.get("structuredContent") {
        out.push(s.clone());
    }
    for c in result
        .get("content")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
    {
        if c.get("type").and_then(Value::as_str) == Some("text") {
            if let Ok(v) = extract_json(c.get("text").and_then(Value::as_str), &mut Vec::new()) {
                out.push(v);
            }
        }
    }
    out
}

/// What the result of a `tools/call` shows.
pub(crate) fn seen_in(result: &Value, map: Option<&ObserveMap>) -> Seen {
    let mut seen = Seen::default();
    for c in result
        .get("content")
        .and_then(Value::as_array)
        .into_iter()
        .flatten()
    {
        match c.get("type").and_then(Value::as_str) {
            Some("text") => {
                if let Some(t) = c.get("text").and_then(Value::as_str) {
                    seen.texts.push(t.to_string());
                }
            }
            Some("image") => {
                let data = c.get("data").and_then(Value::as_str).unwrap_or_default();
                let media = c
                    .get("mimeType")
                    .and_then(Value::as_str)
                    .unwrap_or_default();
                if data.len() > MAX_RESULT_IMAGE_BYTES / 3 * 4 + 4 {
                    continue;
                }
                let Ok(bytes) = base64::engine::general_purpose::STANDARD.decode(data.trim())
                else {
                    continue;
                };
                let sha = sha256_hex(&bytes);
                seen.images.push((sha, image_of(bytes, media)));
            }
            _ => {}
        }
    }
    if let Some(s) = result.get("structuredContent") {
        seen.texts.push(s.to_string());
    }
    for v in json_values(result) {
        if seen.objects.is_none() {
            seen.objects = map
                .and_then(|m| m.objects_of(&v))
                .or_else(|| convention_objects(&v));
        }
        if seen.target_lift_m.is_none() {
            seen.target_lift_m = ["target_lift_m", "lift_m"]
                .iter()
                .find_map(|k| v.get(*k)?.as_f64())
                .or_else(|| Some(v.get("lift_cm")?.as_f64()? * 0.01))
                .filter(|x| x.is_finite());
        }
        if seen.knocked_out.is_empty() {
            if let Some(list) = v.get("knocked_out").and_then(Value::as_array) {
                seen.knocked_out = list
                    .iter()
                    .filter_map(|x| x.as_str().map(str::to_string))
                    .collect();
            }
        }
    }
    seen
}

/// An image of a known format with its size read from its header.
pub(crate) fn image_of(data: Vec<u8>, media_type: &str) -> Result<Image, String> {
    let (format, (width, height)) = match media_type {
        "image/png" => (ImageFormat::Png, png_size(&data)?),
        "image/jpeg" | "image/jpg" => (ImageFormat::Jpeg, jpeg_size(&data)?),
        other => {
            return Err(format!(
                "media type {other:?} is neither image/png nor image/jpeg"
            ))
        }
    };
    Ok(Image {
        format,
        width,
        height,
        data,
    })
}

fn png_size(data: &[u8]) -> Result<(u32, u32), String> {
    let reader = png::Decoder::new(std::io::Cursor::new(data))
        .read_info()
        .map_err(|e| format!("not a PNG: {e}"))?;
    Ok((reader.info().width, reader.info().height))
}

/// Width and height from a JPEG's start-of-frame segment.
pub(crate) fn jpeg_size(data: &[u8]) -> Result<(u32, u32), String> {
    let bad = || "not a JPEG (no start-of-frame segment)".to_string();
    if !data.starts_with(&[0xff, 0xd8]) {
        return Err(bad());
    }
    let mut i = 2;
    while i + 4 <= data.len() {
        if data[i] != 0xff {
            return Err(bad());
        }
        let marker = data[i + 1];
        if marker == 0xff {
            i += 1;
            continue;
        }
        let len = usize::from(u16::from_be_bytes([data[i + 2], data[i + 3]]));
        let sof = matches!(marker, 0xc0..=0xcf) && !matches!(marker, 0xc4 | 0xc8 | 0xcc);
        if sof {
            let s = data.get(i + 5..i + 9).ok_or_else(bad)?;
            let h = u32::from(u16::from_be_bytes([s[0], s[1]]));
            let w = u32::from(u16::from_be_bytes([s[2], s[3]]));
            return Ok((w, h));
        }
        i += 2 + len;
    }
    Err(bad())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn poses_in_the_format_shape_and_through_a_map() {
        let r = json!({"content": [{"type": "text", "text": "{\"objects\": [{\"name\": \"mug\", \"role\": \"target\", \"world_from_object\": {\"translation_m\": [0.1, 0.0, 0.05], \"rotation_xyzw\": [0, 0, 0, 1]}}], \"lift_m\": 0.2, \"knocked_out\": [\"can\"]}"}]});
        let s = seen_in(&r, None);
        let o = s.objects.unwrap();
        assert_eq!((o[0].name.as_str(), o[0].role), ("mug", ObjectRole::Target));
        assert_eq!(s.target_lift_m, Some(0.2));
        assert_eq!(s.knocked_out, ["can"]);
        let map = ObserveMap {
            objects: "/bodies".into(),
            name: "/id".into(),
            position: "/p".into(),
            orientation: Some("/q".into()),
            orientation_order: "wxyz".into(),
            position_unit: "cm".into(),
            target: Some("/goal".into()),
        };
        let r = json!({"structuredContent": {"goal": "box", "bodies": [{"id": "box", "p": [10, 0, 5], "q": [1, 0, 0, 0]}]}});
        let o = seen_in(&r, Some(&map)).objects.unwrap();
        assert_eq!(o[0].world_from_object.translation_m, [0.1, 0.0, 0.05]);
        assert_eq!(o[0].world_from_object.rotation_xyzw, [0.0, 0.0, 0.0, 1.0]);
        assert_eq!(o[0].role, ObjectRole::Target);
        assert!(seen_in(
            &json!({"content": [{"type": "text", "text": "done"}]}),
            None
        )
        .objects
        .is_none());
    }

    #[test]
    fn short_texts_are_no_evidence() {
        let r = json!({"content": [{"type": "text", "text": "done"}, {"type": "text", "text": "mug at (0.412, -0.031), can at (0.5, 0.1)"}]});
        let e = seen_in(&r, None).evidence();
        assert_eq!(e.texts.len(), 1);
    }

    #[test]
    fn jpeg_size_reads_the_frame_header() {
        // SOI, APP0 (length 4), SOF0 with height 2, width 3.
        let jpeg = [
            0xff, 0xd8, 0xff, 0xe0, 0x00, 0x04, 0x00, 0x00, 0xff, 0xc0, 0x00, 0x0b, 0x08, 0x00,
            0x02, 0x00, 0x03, 0x01, 0x01, 0x11, 0x00,
        ];
        assert_eq!(jpeg_size(&jpeg), Ok((3, 2)));
        assert!(jpeg_size(b"\xff\xd8").is_err());
        assert!(jpeg_size(b"GIF89a").is_err());
    }
}
