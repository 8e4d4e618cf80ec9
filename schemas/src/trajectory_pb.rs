//! The binary encoding of `/cleartrace/step/trajectory` (format 1.2): one
//! protobuf message per step holding the samples as columns, so that a
//! reader decodes packed arrays instead of parsing hundreds of JSON floats
//! per sample. The file carries the message's descriptor set as its schema
//! (schema encoding `protobuf`), so every MCAP library and Foxglove decode
//! it. `docs/FORMAT.md` lists the fields; the descriptor and the `.proto`
//! text in `schemas/proto/` ([`proto_text`]) both come from the one field
//! table here.
//!
//! The encoding is lossless: [`decode`] of [`encode`] is the same
//! [`Trajectory`], bit for bit.

use prost::Message;
use prost_types::field_descriptor_proto::{Label, Type};
use prost_types::{DescriptorProto, FieldDescriptorProto, FileDescriptorProto, FileDescriptorSet};

use crate::{Digest, FormatVersion, LinkContact, ObjectPose, Pose3, Trajectory, TrajectorySample};

/// The first format version that writes the trajectory this way.
pub const SINCE: FormatVersion = FormatVersion { major: 1, minor: 2 };

/// The schema name, the message's full protobuf name.
pub const SCHEMA_NAME: &str = "cleartrace.Trajectory";
/// The schema and message encoding of the binary trajectory channel.
pub const ENCODING: &str = "protobuf";

/// Values of one pose: translation x, y, z (m), then the quaternion x, y, z, w.
const POSE: usize = 7;

/// The wire message. Field numbers are the format: they never change.
#[derive(Clone, PartialEq, Message)]
struct Columns {
    #[prost(uint32, tag = "1")]
    step: u32,
    #[prost(double, tag = "2")]
    control_rate_hz: f64,
    #[prost(fixed64, tag = "3")]
    final_digest: u64,
    #[prost(fixed64, repeated, tag = "4")]
    t_ns: Vec<u64>,
    #[prost(uint32, repeated, tag = "5")]
    finger_contacts: Vec<u32>,
    #[prost(fixed64, repeated, tag = "6")]
    digest: Vec<u64>,
    #[prost(uint32, repeated, tag = "7")]
    q_rad_count: Vec<u32>,
    #[prost(double, repeated, tag = "8")]
    q_rad: Vec<f64>,
    #[prost(double, repeated, tag = "9")]
    world_from_tcp: Vec<f64>,
    #[prost(double, repeated, tag = "10")]
    world_from_target: Vec<f64>,
    #[prost(uint32, repeated, tag = "11")]
    geograsp_sample: Vec<u32>,
    #[prost(uint32, repeated, tag = "12")]
    geograsp_count: Vec<u32>,
    #[prost(float, repeated, tag = "13")]
    geograsp: Vec<f32>,
    #[prost(string, repeated, tag = "14")]
    names: Vec<String>,
    #[prost(uint32, repeated, tag = "15")]
    contact_sample: Vec<u32>,
    #[prost(uint32, repeated, tag = "16")]
    contact_object: Vec<u32>,
    #[prost(uint32, repeated, tag = "17")]
    contact_link: Vec<u32>,
    #[prost(double, repeated, tag = "18")]
    contact_force_n: Vec<f64>,
    #[prost(uint32, repeated, tag = "19")]
    pose_sample: Vec<u32>,
    #[prost(uint32, repeated, tag = "20")]
    pose_object: Vec<u32>,
    #[prost(double, repeated, tag = "21")]
    pose: Vec<f64>,
}

/// Every field: name, number, type, whether repeated, and what it holds
/// (the descriptor's comments and the `.proto` text come from here).
const FIELDS: [(&str, i32, Type, bool, &str); 21] = [
    ("step", 1, Type::Uint32, false, "The planning step."),
    ("control_rate_hz", 2, Type::Double, false, "Control ticks per second."),
    ("final_digest", 3, Type::Fixed64, false, "Physics-state digest after the last tick (the state at the start of the step when nothing ran)."),
    ("t_ns", 4, Type::Fixed64, true, "Episode time of each sample (one per sample: N values)."),
    ("finger_contacts", 5, Type::Uint32, true, "Hand links touching the target, per sample (N)."),
    ("digest", 6, Type::Fixed64, true, "Physics-state digest after each tick (N)."),
    ("q_rad_count", 7, Type::Uint32, true, "Joint positions of each sample (N; 19 for the reference robot)."),
    ("q_rad", 8, Type::Double, true, "Joint positions, sample after sample, in the order of the header's joint names (sum of q_rad_count)."),
    ("world_from_tcp", 9, Type::Double, true, "TCP pose per sample: x, y, z (m), then the quaternion x, y, z, w (7 N)."),
    ("world_from_target", 10, Type::Double, true, "Target pose per sample, as world_from_tcp (7 N)."),
    ("geograsp_sample", 11, Type::Uint32, true, "Samples that carry a GeoGrasp observation, increasing (G)."),
    ("geograsp_count", 12, Type::Uint32, true, "Values of each of those observations (G; 59 each)."),
    ("geograsp", 13, Type::Float, true, "The observations' values, one after another (sum of geograsp_count)."),
    ("names", 14, Type::String, true, "Object and link names the contacts and poses refer to by index."),
    ("contact_sample", 15, Type::Uint32, true, "Obstacle contacts: the sample of each, non-decreasing (C)."),
    ("contact_object", 16, Type::Uint32, true, "The obstacle touched, an index into names (C)."),
    ("contact_link", 17, Type::Uint32, true, "The robot link, an index into names (C)."),
    ("contact_force_n", 18, Type::Double, true, "The largest normal force of the tick (N; C values)."),
    ("pose_sample", 19, Type::Uint32, true, "Obstacle poses (10 Hz samples): the sample of each, non-decreasing (P)."),
    ("pose_object", 20, Type::Uint32, true, "The obstacle, an index into names (P)."),
    ("pose", 21, Type::Double, true, "Obstacle poses, 7 values each as world_from_tcp (7 P)."),
];

/// The `FileDescriptorSet` written as the channel's schema data.
pub fn descriptor_set() -> Vec<u8> {
    file_descriptor_set().encode_to_vec()
}

fn file_descriptor_set() -> FileDescriptorSet {
    let field =
        |(name, number, ty, repeated, _): &(&str, i32, Type, bool, &str)| FieldDescriptorProto {
            name: Some((*name).into()),
            number: Some(*number),
            label: Some(if *repeated {
                Label::Repeated
            } else {
                Label::Optional
            } as i32),
            r#type: Some(*ty as i32),
            json_name: Some(json_name(name)),
            ..Default::default()
        };
    let message = DescriptorProto {
        name: Some("Trajectory".into()),
        field: FIELDS.iter().map(field).collect(),
        ..Default::default()
    };
    FileDescriptorSet {
        file: vec![FileDescriptorProto {
            name: Some("cleartrace/trajectory.proto".into()),
            package: Some("cleartrace".into()),
            message_type: vec![message],
            syntax: Some("proto3".into()),
            ..Default::default()
        }],
    }
}

/// protoc's JSON name: lower camel case.
fn json_name(name: &str) -> String {
    let mut out = String::new();
    let mut upper = false;
    for c in name.chars() {
        if c == '_' {
            upper = true;
        } else if upper {
            out.push(c.to_ascii_uppercase());
            upper = false;
        } else {
            out.push(c);
        }
    }
    out
}

/// The `.proto` text of the message (committed as
/// `schemas/proto/cleartrace/trajectory.proto`).
pub fn proto_text() -> String {
    let mut s = String::from(
        "// The binary trajectory of format 1.2 (docs/FORMAT.md, \"Trajectories\").\n\
         // Generated from cleartrace_schemas::trajectory_pb; every file carries\n\
         // the same message as its FileDescriptorSet schema.\n\
         syntax = \"proto3\";\n\npackage cleartrace;\n\n\
         // One step's control-rate trajectory as columns: N samples, G GeoGrasp\n\
         // observations, C obstacle contacts and P obstacle poses.\n\
         message Trajectory {\n",
    );
    for (name, number, ty, repeated, doc) in FIELDS {
        let ty = match ty {
            Type::Uint32 => "uint32",
            Type::Double => "double",
            Type::Fixed64 => "fixed64",
            Type::Float => "float",
            Type::String => "string",
            _ => unreachable!("no other field types"),
        };
        let label = if repeated { "repeated " } else { "" };
        s.push_str(&format!("  // {doc}\n  {label}{ty} {name} = {number};\n"));
    }
    s.push_str("}\n");
    s
}

fn flat(p: &Pose3, out: &mut Vec<f64>) {
    out.extend_from_slice(&p.translation_m);
    out.extend_from_slice(&p.rotation_xyzw);
}

fn pose_at(v: &[f64], i: usize) -> Pose3 {
    let p = &v[i * POSE..(i + 1) * POSE];
    Pose3 {
        translation_m: [p[0], p[1], p[2]],
        rotation_xyzw: [p[3], p[4], p[5], p[6]],
    }
}

/// Interns `name` in the message's name table.
fn intern(
    names: &mut Vec<String>,
    index: &mut std::collections::HashMap<String, u32>,
    name: &str,
) -> u32 {
    if let Some(&i) = index.get(name) {
        return i;
    }
    let i = names.len() as u32;
    names.push(name.to_string());
    index.insert(name.to_string(), i);
    i
}

/// Encodes `t` into `buf` (cleared first).
pub fn encode(t: &Trajectory, buf: &mut Vec<u8>) {
    let n = t.samples.len();
    let mut c = Columns {
        step: t.step,
        control_rate_hz: t.control_rate_hz,
        final_digest: t.final_digest.0,
        t_ns: Vec::with_capacity(n),
        finger_contacts: Vec::with_capacity(n),
        digest: Vec::with_capacity(n),
        q_rad_count: Vec::with_capacity(n),
        q_rad: Vec::with_capacity(n * 19),
        world_from_tcp: Vec::with_capacity(n * POSE),
        world_from_target: Vec::with_capacity(n * POSE),
        ..Default::default()
    };
    let mut index = std::collections::HashMap::new();
    for (i, s) in t.samples.iter().enumerate() {
        let i = i as u32;
        c.t_ns.push(s.t_ns);
        c.finger_contacts.push(s.finger_contacts);
        c.digest.push(s.digest.0);
        c.q_rad_count.push(s.q_rad.len() as u32);
        c.q_rad.extend_from_slice(&s.q_rad);
        flat(&s.world_from_tcp, &mut c.world_from_tcp);
        flat(&s.world_from_target, &mut c.world_from_target);
        if let Some(g) = &s.geograsp {
            c.geograsp_sample.push(i);
            c.geograsp_count.push(g.len() as u32);
            c.geograsp.extend_from_slice(g);
        }
        for k in &s.obstacle_contacts {
            c.contact_sample.push(i);
            c.contact_object
                .push(intern(&mut c.names, &mut index, &k.object));
            c.contact_link
                .push(intern(&mut c.names, &mut index, &k.link));
            c.contact_force_n.push(k.force_n);
        }
        for p in &s.obstacle_poses {
            c.pose_sample.push(i);
            c.pose_object
                .push(intern(&mut c.names, &mut index, &p.name));
            flat(&p.world_from_object, &mut c.pose);
        }
    }
    buf.clear();
    buf.reserve(c.encoded_len());
    c.encode(buf).expect("a Vec grows as needed");
}

/// Checks that column `name` has `want` values.
fn count(name: &str, got: usize, want: usize, of: &str) -> Result<(), String> {
    if got == want {
        Ok(())
    } else {
        Err(format!("{name} has {got} values, expected {want} ({of})"))
    }
}

/// Splits `values` into runs of `counts`, checking their sum.
fn runs<'a, T>(name: &str, counts: &'a [u32], values: &'a [T]) -> Result<Vec<&'a [T]>, String> {
    let total: u64 = counts.iter().map(|&c| u64::from(c)).sum();
    count(name, values.len(), total as usize, "the sum of its counts")?;
    let mut at = 0;
    Ok(counts
        .iter()
        .map(|&c| {
            let r = &values[at..at + c as usize];
            at += c as usize;
            r
        })
        .collect())
}

/// Checks that `samples` (the sample of each row) are below `n` and in order.
fn sample_column(name: &str, samples: &[u32], n: usize, strict: bool) -> Result<(), String> {
    for (j, w) in samples.windows(2).enumerate() {
        if w[1] < w[0] || (strict && w[1] == w[0]) {
            return Err(format!(
                "{name}[{}] = {} comes after {}: samples must be in order",
                j + 1,
                w[1],
                w[0]
            ));
        }
    }
    match samples.last() {
        Some(&last) if last as usize >= n => Err(format!(
            "{name} names sample {last}, but the trajectory has {n} samples"
        )),
        _ => Ok(()),
    }
}

fn name_at<'a>(names: &'a [String], field: &str, j: usize, i: u32) -> Result<&'a str, String> {
    names
        .get(i as usize)
        .map(String::as_str)
        .ok_or_else(|| format!("{field}[{j}] = {i}, but names has {} entries", names.len()))
}

/// A packed column of fixed-width values, as it is on the wire.
enum Packed<'a> {
    U64(&'a mut Vec<u64>),
    F64(&'a mut Vec<f64>),
    F32(&'a mut Vec<f32>),
}

impl Packed<'_> {
    fn width(&self) -> usize {
        match self {
            Packed::U64(_) | Packed::F64(_) => 8,
            Packed::F32(_) => 4,
        }
    }

    /// Appends the values of `bytes` (a multiple of the width).
    fn extend(self, bytes: &[u8]) {
        match self {
            Packed::U64(v) => v.extend(
                bytes
                    .chunks_exact(8)
                    .map(|b| u64::from_le_bytes(b.try_into().expect("8 bytes"))),
            ),
            Packed::F64(v) => v.extend(
                bytes
                    .chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes"))),
            ),
            Packed::F32(v) => v.extend(
                bytes
                    .chunks_exact(4)
                    .map(|b| f32::from_le_bytes(b.try_into().expect("4 bytes"))),
            ),
        }
    }
}

/// `Columns::decode`, with the packed fixed-width columns (nearly all of a
/// message's bytes) copied in one pass each, where prost appends them value
/// by value into a growing `Vec`. Every other field, a column written
/// unpacked and anything malformed go through prost's own `merge_field`,
/// so the result and the errors are prost's.
fn decode_columns(mut buf: &[u8]) -> Result<Columns, prost::DecodeError> {
    use prost::encoding::{decode_key, decode_varint, DecodeContext, WireType};
    let mut c = Columns::default();
    while !buf.is_empty() {
        let (tag, wire_type) = decode_key(&mut buf)?;
        if wire_type == WireType::LengthDelimited {
            let column = match tag {
                4 => Some(Packed::U64(&mut c.t_ns)),
                6 => Some(Packed::U64(&mut c.digest)),
                8 => Some(Packed::F64(&mut c.q_rad)),
                9 => Some(Packed::F64(&mut c.world_from_tcp)),
                10 => Some(Packed::F64(&mut c.world_from_target)),
                13 => Some(Packed::F32(&mut c.geograsp)),
                18 => Some(Packed::F64(&mut c.contact_force_n)),
                21 => Some(Packed::F64(&mut c.pose)),
                _ => None,
            };
            if let Some(column) = column {
                let mut peek = buf;
                let len = decode_varint(&mut peek)?;
                if let Some(bytes) = usize::try_from(len)
                    .ok()
                    .filter(|&n| n % column.width() == 0)
                    .and_then(|n| peek.get(..n))
                {
                    column.extend(bytes);
                    buf = &peek[bytes.len()..];
                    continue;
                }
            }
        }
        c.merge_field(tag, wire_type, &mut buf, DecodeContext::default())?;
    }
    Ok(c)
}

/// Decodes one trajectory message, checking that its columns agree.
pub fn decode(data: &[u8]) -> Result<Trajectory, DecodeError> {
    decode_text(data).map_err(DecodeError)
}

fn decode_text(data: &[u8]) -> Result<Trajectory, String> {
    let c =
        decode_columns(data).map_err(|e| format!("not a protobuf cleartrace.Trajectory: {e}"))?;
    let n = c.t_ns.len();
    let per_sample = "one per sample";
    count("finger_contacts", c.finger_contacts.len(), n, per_sample)?;
    count("digest", c.digest.len(), n, per_sample)?;
    count("q_rad_count", c.q_rad_count.len(), n, per_sample)?;
    let seven = "7 per sample";
    count("world_from_tcp", c.world_from_tcp.len(), POSE * n, seven)?;
    count(
        "world_from_target",
        c.world_from_target.len(),
        POSE * n,
        seven,
    )?;
    let q = runs("q_rad", &c.q_rad_count, &c.q_rad)?;
    let g_rows = c.geograsp_sample.len();
    count(
        "geograsp_count",
        c.geograsp_count.len(),
        g_rows,
        "one per entry of geograsp_sample",
    )?;
    let g = runs("geograsp", &c.geograsp_count, &c.geograsp)?;
    sample_column("geograsp_sample", &c.geograsp_sample, n, true)?;
    let k = c.contact_sample.len();
    let per_contact = "one per entry of contact_sample";
    count("contact_object", c.contact_object.len(), k, per_contact)?;
    count("contact_link", c.contact_link.len(), k, per_contact)?;
    count("contact_force_n", c.contact_force_n.len(), k, per_contact)?;
    sample_column("contact_sample", &c.contact_sample, n, false)?;
    let p = c.pose_sample.len();
    count(
        "pose_object",
        c.pose_object.len(),
        p,
        "one per entry of pose_sample",
    )?;
    count("pose", c.pose.len(), POSE * p, "7 per entry of pose_sample")?;
    sample_column("pose_sample", &c.pose_sample, n, false)?;

    // Every contact and pose row copies its names: a hostile message of many
    // rows naming one long name must not make that copy unbounded.
    let name_bytes = |i: &u32| c.names.get(*i as usize).map_or(0, |n| n.len() as u64);
    let copied: u64 = c
        .contact_object
        .iter()
        .chain(&c.contact_link)
        .chain(&c.pose_object)
        .map(name_bytes)
        .sum();
    if copied > 16 * data.len() as u64 + (1 << 20) {
        return Err(format!(
            "its contacts and poses name {copied} bytes of names, far more than the message holds"
        ));
    }
    let mut samples: Vec<TrajectorySample> = (0..n)
        .map(|i| TrajectorySample {
            t_ns: c.t_ns[i],
            q_rad: q[i].to_vec(),
            world_from_tcp: pose_at(&c.world_from_tcp, i),
            world_from_target: pose_at(&c.world_from_target, i),
            finger_contacts: c.finger_contacts[i],
            digest: Digest(c.digest[i]),
            geograsp: None,
            obstacle_contacts: Vec::new(),
            obstacle_poses: Vec::new(),
        })
        .collect();
    for (&i, values) in c.geograsp_sample.iter().zip(g) {
        samples[i as usize].geograsp = Some(values.to_vec());
    }
    for j in 0..k {
        let contact = LinkContact {
            object: name_at(&c.names, "contact_object", j, c.contact_object[j])?.to_string(),
            link: name_at(&c.names, "contact_link", j, c.contact_link[j])?.to_string(),
            force_n: c.contact_force_n[j],
        };
        samples[c.contact_sample[j] as usize]
            .obstacle_contacts
            .push(contact);
    }
    for j in 0..p {
        let pose = ObjectPose {
            name: name_at(&c.names, "pose_object", j, c.pose_object[j])?.to_string(),
            world_from_object: pose_at(&c.pose, j),
        };
        samples[c.pose_sample[j] as usize].obstacle_poses.push(pose);
    }
    Ok(Trajectory {
        step: c.step,
        control_rate_hz: c.control_rate_hz,
        samples,
        final_digest: Digest(c.final_digest),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sample(i: u64) -> TrajectorySample {
        let x = i as f64;
        TrajectorySample {
            t_ns: 1_000 + i * 16_666_667,
            q_rad: (0..19).map(|j| x * 0.01 + f64::from(j)).collect(),
            world_from_tcp: Pose3::from_translation(x, -0.0, 5e-324),
            world_from_target: Pose3 {
                translation_m: [f64::MAX, -1.5, 0.1],
                rotation_xyzw: [0.0, 0.0, std::f64::consts::FRAC_1_SQRT_2, 0.1 + 0.2],
            },
            finger_contacts: (i % 5) as u32,
            digest: Digest(i.wrapping_mul(0x9e3779b97f4a7c15)),
            geograsp: (i % 3 == 0).then(|| (0..59).map(|j| j as f32 * 0.1 - 2.0).collect()),
            obstacle_contacts: if i % 4 == 1 {
                vec![
                    LinkContact {
                        object: "mug".into(),
                        link: "palm".into(),
                        force_n: 0.25,
                    },
                    LinkContact {
                        object: "apple".into(),
                        link: "index_distal".into(),
                        force_n: 3.0,
                    },
                ]
            } else {
                Vec::new()
            },
            obstacle_poses: if i % 6 == 0 {
                vec![ObjectPose {
                    name: "mug".into(),
                    world_from_object: Pose3::from_translation(0.1, 0.2, x),
                }]
            } else {
                Vec::new()
            },
        }
    }

    fn trajectory(n: u64) -> Trajectory {
        Trajectory {
            step: 3,
            control_rate_hz: 59.99999687075631,
            samples: (0..n).map(sample).collect(),
            final_digest: Digest(0xdead_beef_0123_4567),
        }
    }

    #[test]
    fn decode_of_encode_is_the_same_trajectory() {
        let mut buf = Vec::new();
        for n in [0, 1, 2, 13, 450] {
            let t = trajectory(n);
            encode(&t, &mut buf);
            let back = decode(&buf).unwrap();
            assert_eq!(back, t, "{n} samples");
            // -0.0 and the subnormal survive bit for bit.
            if n > 0 {
                let p = back.samples[0].world_from_tcp.translation_m;
                assert_eq!(
                    (p[1].to_bits(), p[2].to_bits()),
                    ((-0.0f64).to_bits(), 5e-324f64.to_bits())
                );
            }
        }
        let mut odd = trajectory(3);
        odd.samples[1].geograsp = Some(Vec::new());
        odd.samples[2].q_rad.truncate(7);
        encode(&odd, &mut buf);
        assert_eq!(decode(&buf).unwrap(), odd);
    }

    #[test]
    fn the_fast_column_decoder_agrees_with_prost() {
        use prost::encoding::{double, fixed64};
        let mut buf = Vec::new();
        encode(&trajectory(13), &mut buf);
        assert_eq!(
            decode_columns(&buf).unwrap(),
            Columns::decode(buf.as_slice()).unwrap()
        );
        // Unpacked columns, and packed ones split in two, as other writers
        // may write them.
        let mut other = Vec::new();
        double::encode_repeated(8, &[1.0, -0.0, 5e-324], &mut other);
        double::encode_packed(9, &[1.0, 2.0], &mut other);
        double::encode_packed(9, &[3.0], &mut other);
        fixed64::encode_packed(4, &[7, 8], &mut other);
        fixed64::encode_repeated(4, &[9], &mut other);
        let fast = decode_columns(&other).unwrap();
        assert_eq!(fast, Columns::decode(other.as_slice()).unwrap());
        assert_eq!(fast.world_from_tcp, vec![1.0, 2.0, 3.0]);
        assert_eq!(fast.t_ns, vec![7, 8, 9]);
        assert_eq!(fast.q_rad[2].to_bits(), 5e-324f64.to_bits());
        // Cut anywhere, or with a packed length that is not a whole number
        // of values: an error exactly where prost gives one.
        encode(&trajectory(2), &mut buf);
        for cut in 0..buf.len() {
            assert_eq!(
                decode_columns(&buf[..cut]).ok(),
                Columns::decode(&buf[..cut]).ok(),
                "cut at {cut}"
            );
        }
        let ragged = [0x42u8, 3, 0, 0, 0];
        assert!(decode_columns(&ragged).is_err() && Columns::decode(&ragged[..]).is_err());
    }

    #[test]
    fn inconsistent_columns_are_named() {
        let mut buf = Vec::new();
        encode(&trajectory(4), &mut buf);
        let mut c = Columns::decode(buf.as_slice()).unwrap();
        c.digest.pop();
        let e = decode(&c.encode_to_vec()).unwrap_err().to_string();
        assert_eq!(e, "digest has 3 values, expected 4 (one per sample)");

        let mut c = Columns::decode(buf.as_slice()).unwrap();
        *c.contact_sample.last_mut().unwrap() = 9;
        let e = decode(&c.encode_to_vec()).unwrap_err().to_string();
        assert!(
            e.contains("contact_sample names sample 9, but the trajectory has 4 samples"),
            "{e}"
        );

        let mut c = Columns::decode(buf.as_slice()).unwrap();
        c.contact_link[0] = 40;
        let e = decode(&c.encode_to_vec()).unwrap_err().to_string();
        assert!(e.contains("contact_link[0] = 40, but names has"), "{e}");

        let mut c = Columns::decode(buf.as_slice()).unwrap();
        c.q_rad_count[0] = u32::MAX;
        let e = decode(&c.encode_to_vec()).unwrap_err().to_string();
        assert!(e.starts_with("q_rad has 76 values, expected"), "{e}");

        // Many rows naming one long name: refused, not copied.
        let mut c = Columns::decode(buf.as_slice()).unwrap();
        c.names[0] = "x".repeat(1 << 16);
        let rows = 4000;
        c.contact_sample = vec![3; rows];
        c.contact_object = vec![0; rows];
        c.contact_link = vec![0; rows];
        c.contact_force_n = vec![1.0; rows];
        let e = decode(&c.encode_to_vec()).unwrap_err().to_string();
        assert!(e.contains("bytes of names"), "{e}");

        let e = decode(b"\xff\xff\xff").unwrap_err().to_string();
        assert!(e.starts_with("not a protobuf cleartrace.Trajectory"), "{e}");
    }

    #[test]
    fn the_descriptor_describes_the_wire_message() {
        let set = FileDescriptorSet::decode(descriptor_set().as_slice()).unwrap();
        let m = &set.file[0].message_type[0];
        assert_eq!(
            format!("{}.{}", set.file[0].package(), m.name()),
            SCHEMA_NAME
        );
        // Every field of the descriptor round-trips through the wire
        // message: encode a trajectory with every column non-empty and
        // check each tag is present.
        let mut buf = Vec::new();
        encode(&trajectory(7), &mut buf);
        let mut tags = std::collections::BTreeSet::new();
        let mut rest = buf.as_slice();
        while !rest.is_empty() {
            let (key, wire) = prost::encoding::decode_key(&mut rest).unwrap();
            tags.insert(key as i32);
            prost::encoding::skip_field(wire, key, &mut rest, Default::default()).unwrap();
        }
        let described: std::collections::BTreeSet<i32> =
            m.field.iter().map(|f| f.number()).collect();
        assert_eq!(tags, described);
    }
}

/// Why a trajectory message could not be decoded: the field at fault and what is wrong with it.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
#[error("{0}")]
pub struct DecodeError(pub String);
