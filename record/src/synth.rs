//! Synthetic episodes with realistic shapes and sizes: a 128x128 PNG, a
//! handful of objects, a few hundred control samples of 19 joints per step.
//! They feed the format tests, the benchmarks and the format fixtures; they
//! are not physics (the simulation records real episodes).

use std::collections::BTreeMap;

use cleartrace_schemas::*;

/// What to synthesise.
#[derive(Debug, Clone)]
pub struct SynthSpec {
    pub episode_id: String,
    pub steps: u32,
    pub objects: usize,
    pub samples_per_step: usize,
    pub success: bool,
    /// Step whose reply failed to parse (`invalid_json`), if any.
    pub invalid_reply_at: Option<u32>,
    pub seed: u64,
}

impl Default for SynthSpec {
    fn default() -> Self {
        SynthSpec {
            episode_id: "synthetic".into(),
            steps: 4,
            objects: 5,
            samples_per_step: 60,
            success: true,
            invalid_reply_at: None,
            seed: 1,
        }
    }
}

impl SynthSpec {
    /// The workload of `cleartrace perf io` (and of
    /// `examples/profile_io.rs`, which profiles it): realistic planning
    /// steps, 10 objects and 300 control samples each.
    pub fn perf_io(steps: u32) -> SynthSpec {
        SynthSpec {
            episode_id: "perf".into(),
            steps,
            objects: 10,
            samples_per_step: 300,
            ..Default::default()
        }
    }

    /// The episode `cleartrace fixtures synth-record` writes step by step.
    pub fn streaming(steps: u32, seed: u64) -> SynthSpec {
        SynthSpec {
            episode_id: format!("stream-{seed}"),
            steps,
            objects: 6,
            samples_per_step: 120,
            seed,
            ..Default::default()
        }
    }
}

/// A fixed creation time so that synthetic files are byte-identical across runs.
pub const SYNTH_CREATED_UNIX_NS: u64 = 1_765_584_000_000_000_000;

const POOL: [(&str, &str, [f64; 3]); 10] = [
    ("apple", "013_apple", [0.075, 0.075, 0.075]),
    ("orange", "017_orange", [0.07, 0.07, 0.07]),
    ("foam_brick", "061_foam_brick", [0.05, 0.075, 0.05]),
    ("mug", "025_mug", [0.12, 0.09, 0.08]),
    ("pear", "016_pear", [0.06, 0.06, 0.1]),
    (
        "mini_soccer_ball",
        "053_mini_soccer_ball",
        [0.14, 0.14, 0.14],
    ),
    ("rubiks_cube", "077_rubiks_cube", [0.057, 0.057, 0.057]),
    (
        "potted_meat_can",
        "010_potted_meat_can",
        [0.097, 0.053, 0.079],
    ),
    ("tuna_fish_can", "007_tuna_fish_can", [0.085, 0.085, 0.033]),
    ("lego_duplo", "073-e_lego_duplo", [0.064, 0.032, 0.024]),
];

/// SplitMix64: tiny, deterministic, good enough for test data.
pub struct Rng(pub u64);
impl Rng {
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn unit(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Uniform in 0..n (n > 0).
    pub fn below(&mut self, n: usize) -> usize {
        (self.next_u64() % n as u64) as usize
    }
    fn range(&mut self, lo: f64, hi: f64) -> f64 {
        lo + (hi - lo) * self.unit()
    }
}

fn yaw_quat(yaw: f64) -> [f64; 4] {
    [0.0, 0.0, (yaw / 2.0).sin(), (yaw / 2.0).cos()]
}

/// A synthetic episode: header, steps and outcome.
pub fn episode(spec: &SynthSpec) -> (EpisodeHeader, Vec<StepRecord>, EpisodeOutcome) {
    let mut rng = Rng(spec.seed);
    let n = spec.objects.clamp(1, POOL.len());
    let mut objects: Vec<(SceneObject, [f64; 3])> = Vec::new();
    for (name, id, size) in POOL.iter().take(n) {
        let pose = PlanarPose {
            x_m: rng.range(-0.1, 0.1),
            y_m: rng.range(-0.1, 0.1),
            yaw_rad: rng.range(-3.1, 3.1),
        };
        objects.push((
            SceneObject {
                name: name.to_string(),
                object_id: id.to_string(),
                pose,
                settled: None,
                geometry: None,
            },
            *size,
        ));
    }
    let scene = SceneConfig {
        benchmark: "synthetic".into(),
        scene_id: format!("{}-scene", spec.episode_id),
        target: objects[0].0.clone(),
        obstacles: objects[1..].iter().map(|(o, _)| o.clone()).collect(),
        level: ((n.saturating_sub(1)) / 2).clamp(1, 3) as u8,
        scene_index: 0,
        seed: Some(spec.seed),
    };
    let robot = RobotDescription::default();
    let header = EpisodeHeader {
        format_version: FORMAT_VERSION,
        episode_id: spec.episode_id.clone(),
        created_unix_ns: SYNTH_CREATED_UNIX_NS,
        source: Source::Sim,
        robot: robot.clone(),
        method: Method::Full,
        planner: PlannerConfig {
            kind: PlannerKind::Scripted,
            request: VlmRequest {
                model: Some("synthetic".into()),
                temperature: Some(0.0),
                ..Default::default()
            },
            prompt_template_version: Some("adaclear-v1".into()),
            max_steps: 40,
            max_replans: 5,
            settings: BTreeMap::new(),
        },
        scene,
        software: SoftwareInfo::default(),
        seed: spec.seed,
        lineage: None,
        settings: BTreeMap::from([("generator".to_string(), "cleartrace synth".to_string())]),
        absent: Vec::new(),
    };
    let dt_ns = (1e9 / robot.control_rate_hz) as u64;
    let mut t_ns = 0u64;
    let mut steps = Vec::new();
    let mut digest = spec.seed.wrapping_mul(0x100_0000_01b3);
    let mut lift = 0.0;
    for k in 0..spec.steps {
        let last = k + 1 == spec.steps;
        let detected: Vec<DetectedObject> = objects
            .iter()
            .enumerate()
            .map(|(i, (o, size))| DetectedObject {
                name: o.name.clone(),
                object_id: o.object_id.clone(),
                role: if i == 0 {
                    ObjectRole::Target
                } else {
                    ObjectRole::Obstacle
                },
                world_from_object: Pose3 {
                    translation_m: [o.pose.x_m, o.pose.y_m, size[2] / 2.0],
                    rotation_xyzw: yaw_quat(o.pose.yaw_rad),
                },
                size_m: Some(*size),
            })
            .collect();
        let png = render_png(&detected, 128, 128);
        let image = Image {
            format: ImageFormat::Png,
            width: 128,
            height: 128,
            data: png,
        };
        let camera = CameraInfo {
            frame_id: "camera".into(),
            width: 128,
            height: 128,
            fx: 110.0,
            fy: 110.0,
            cx: 64.0,
            cy: 64.0,
            world_from_camera: Pose3 {
                translation_m: [0.55, 0.0, 0.45],
                rotation_xyzw: [0.0, 0.0, 0.0, 1.0],
            },
        };
        let observation = Observation {
            step: k,
            t_ns,
            objects: detected.clone(),
            camera,
            image: image.reference(topics::CAMERA_RGB),
            depth: None,
            absent: Vec::new(),
        };
        let messages = vec![
            ChatMessage {
                role: ChatRole::System,
                extra: Default::default(),
                content: vec![ContentPart::Text {
                    text: "You are a careful and disciplined robot manipulation planner.".into(),
                }],
            },
            ChatMessage {
                role: ChatRole::User,
                extra: Default::default(),
                content: vec![
                    ContentPart::ImageUrl {
                        image_sha256: observation.image.sha256.clone(),
                        media_type: "image/png".into(),
                    },
                    ContentPart::Text {
                        text: format!("Step {k}: output the next action in JSON."),
                    },
                ],
            },
        ];
        let prompt = Prompt::new(k, "adaclear-v1", messages);
        let invalid = spec.invalid_reply_at == Some(k);
        let (action, raw) = if invalid {
            (
                StepAction::invalid(
                    k,
                    ErrorCode::InvalidJson,
                    "reply is not JSON: expected value at line 1 column 1",
                ),
                "I think we should push the mug".to_string(),
            )
        } else if last {
            let a = StepAction::valid(k, Action::Grasp {}, "the target is clear; grasp it");
            (
                a,
                r#"{"action": "grasp", "args": {}, "reason": "the target is clear; grasp it"}"#
                    .to_string(),
            )
        } else {
            let side = Side::ALL[(k as usize) % 3];
            let a = StepAction::valid(
                k,
                Action::Push { side, dist_m: 0.05 },
                format!(
                    "{} blocks the approach",
                    detected
                        .get(1)
                        .map(|d| d.name.as_str())
                        .unwrap_or("an obstacle")
                ),
            );
            let raw = serde_json::json!({"action": "push", "args": {"side": side.as_str(), "dist_m": 0.05}, "reason": a.reason}).to_string();
            (a, raw)
        };
        let vlm = VlmExchange {
            step: k,
            source: ResponseSource::Scripted,
            request: header.planner.request.clone(),
            raw_reply: Some(raw),
            reasoning: None,
            tool_calls: Vec::new(),
            latency_s: 0.25 + 0.01 * k as f64,
            usage: Some(TokenUsage {
                prompt_tokens: 900,
                completion_tokens: 40,
                total_tokens: 940,
            }),
            cache_key: sha256_hex(prompt.sha256.as_bytes()),
            cache: CacheStatus::Bypass,
            http_status: None,
            transport_error: None,
            attempts: 1,
            finish_reason: Some("stop".into()),
        };
        let samples_n = if invalid { 0 } else { spec.samples_per_step };
        let mut samples = Vec::with_capacity(samples_n);
        for i in 0..samples_n {
            t_ns += dt_ns;
            digest = digest.rotate_left(7) ^ (i as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15);
            let phase = i as f64 / samples_n.max(1) as f64;
            if last {
                lift = 0.2 * phase;
            }
            let q: Vec<f64> = (0..NUM_JOINTS)
                .map(|j| ((j as f64) * 0.3 + phase * 1.7 + k as f64).sin() * 0.8)
                .collect();
            let target = &detected[0].world_from_object;
            samples.push(TrajectorySample {
                t_ns,
                q_rad: q,
                world_from_tcp: Pose3 {
                    translation_m: [0.3 + 0.1 * phase, 0.05 * phase, 0.25 - 0.1 * phase],
                    rotation_xyzw: [1.0, 0.0, 0.0, 0.0],
                },
                world_from_target: Pose3 {
                    translation_m: [
                        target.translation_m[0],
                        target.translation_m[1],
                        target.translation_m[2] + lift,
                    ],
                    rotation_xyzw: target.rotation_xyzw,
                },
                finger_contacts: if last && phase > 0.3 { 4 } else { 0 },
                digest: Digest(digest),
                geograsp: None,
                obstacle_contacts: Vec::new(),
                obstacle_poses: Vec::new(),
            });
        }
        let final_digest = samples.last().map(|s| s.digest).unwrap_or(Digest(digest));
        let success = !invalid && (!last || spec.success);
        let feedback = match (&action.action, &action.error) {
            (Some(a), _) => Feedback {
                action: a.kind().as_str().into(),
                success,
                error: if success {
                    None
                } else {
                    Some(ErrorCode::GripperSlip)
                },
                message: if success {
                    "ok".into()
                } else {
                    "gripper slip: target dropped".into()
                },
                code: None,
            },
            (None, Some(e)) => Feedback {
                action: "unknown".into(),
                success: false,
                error: Some(e.code),
                message: e.message.clone(),
                code: None,
            },
            (None, None) => unreachable!("synthetic steps always have an action or an error"),
        };
        if last && !spec.success {
            lift = 0.0;
        }
        t_ns += dt_ns;
        let outcome = StepOutcome {
            step: k,
            feedback,
            t_end_ns: t_ns,
            target_lift_m: lift,
            knocked_out: vec![],
            knocked_out_t_ns: vec![],
            objects_after: vec![],
        };
        let trajectory = Trajectory {
            step: k,
            control_rate_hz: robot.control_rate_hz,
            samples,
            final_digest,
        };
        steps.push(StepRecord {
            observation,
            image,
            depth: None,
            prompt,
            vlm,
            action,
            trajectory,
            outcome,
        });
        // Each push moves the first obstacle a little, so consecutive images differ.
        if let Some((o, _)) = objects.get_mut(1) {
            o.pose.x_m += 0.01;
        }
    }
    let outcome = EpisodeOutcome {
        success: Some(spec.success),
        termination: if spec.success {
            Termination::Success
        } else {
            Termination::StepBudget
        },
        root_cause: None,
        steps: spec.steps,
        replans: if spec.invalid_reply_at.is_some() {
            1
        } else {
            0
        },
        final_target_lift_m: lift,
        max_target_lift_m: if spec.success { lift } else { 0.12 },
        hold_time_s: if spec.success { 2.0 } else { 0.0 },
        episode_time_s: t_ns as f64 * 1e-9,
        wall_time_s: 0.0,
        message: if spec.success {
            "target lifted 0.20 m and held 2.0 s".into()
        } else {
            "target slipped during lift".into()
        },
    };
    (header, steps, outcome)
}

/// A top-down picture: table, and a disc per object in its colour.
pub fn render_png(objects: &[DetectedObject], width: u32, height: u32) -> Vec<u8> {
    let mut px = vec![0u8; (width * height * 3) as usize];
    for y in 0..height {
        for x in 0..width {
            let i = ((y * width + x) * 3) as usize;
            px[i..i + 3].copy_from_slice(&[120, 100, 80]);
            // Objects, as discs of their footprint, workspace +-0.16 m.
            let wx = (x as f64 / width as f64 - 0.5) * 0.32;
            let wy = (0.5 - y as f64 / height as f64) * 0.32;
            for (k, o) in objects.iter().enumerate() {
                let [ox, oy, _] = o.world_from_object.translation_m;
                let r = o.size_m.map(|s| s[0].max(s[1]) / 2.0).unwrap_or(0.03);
                let d2 = (wx - ox).powi(2) + (wy - oy).powi(2);
                if d2 < r * r {
                    let shade = (1.0 - d2 / (r * r) * 0.4) as f32;
                    let c = palette(k);
                    px[i] = (c[0] as f32 * shade) as u8;
                    px[i + 1] = (c[1] as f32 * shade) as u8;
                    px[i + 2] = (c[2] as f32 * shade) as u8;
                }
            }
        }
    }
    encode_png_rgb(&px, width, height)
}

fn palette(k: usize) -> [u8; 3] {
    const P: [[u8; 3]; 10] = [
        [220, 40, 40],
        [250, 150, 30],
        [240, 220, 60],
        [60, 110, 200],
        [150, 200, 60],
        [240, 240, 240],
        [40, 160, 90],
        [170, 60, 160],
        [90, 200, 210],
        [230, 120, 160],
    ];
    P[k % P.len()]
}

/// Encodes RGB8 pixels as PNG.
pub fn encode_png_rgb(rgb: &[u8], width: u32, height: u32) -> Vec<u8> {
    let mut out = Vec::new();
    {
        let mut enc = png::Encoder::new(&mut out, width, height);
        enc.set_color(png::ColorType::Rgb);
        enc.set_depth(png::BitDepth::Eight);
        enc.set_compression(png::Compression::Fast);
        // Writing to a Vec cannot fail for a correctly sized buffer.
        if let Ok(mut w) = enc.write_header() {
            let _ = w.write_image_data(rgb);
        }
    }
    out
}
