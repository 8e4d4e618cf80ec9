//! The Parquet dataset: `episodes/run=NAME/part-0.parquet` and
//! `steps/run=NAME/part-0.parquet` (hive partitioning, zstd), and
//! `dataset.json` with the counts, the skipped files and the taxonomy used.
//!
//! The `run` column lives in the directory names only, as hive partitioning
//! expects: DuckDB, pyarrow and Polars add it when they read the dataset.

use std::fs::{self, File};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use arrow::array::{
    ArrayRef, BooleanBuilder, Float64Builder, Int32Builder, Int64Builder, ListBuilder, RecordBatch,
    StringBuilder,
};
use arrow::datatypes::{DataType, Field, Schema, SchemaRef};
use cleartrace_record::durable::{self, DirLock};
use parquet::arrow::ArrowWriter;
use parquet::basic::{Compression, ZstdLevel};
use parquet::file::properties::WriterProperties;
use serde::{Deserialize, Serialize};

use crate::error::{AnalyzeError, Result};
use crate::rows::{episode_rows, EpisodeRow, StepRow};
use crate::taxonomy::TaxonomyConfig;

/// Version of the dataset layout, in `dataset.json`.
pub const DATASET_VERSION: u32 = 2;
const MANIFEST: &str = "dataset.json";
const EPISODE_BATCH: usize = 16 * 1024;
const STEP_BATCH: usize = 64 * 1024;

fn field(name: &str, t: DataType, nullable: bool) -> Field {
    Field::new(name, t, nullable)
}

fn list_of_strings(name: &str) -> Field {
    Field::new(
        name,
        DataType::List(Arc::new(Field::new("item", DataType::Utf8, true))),
        false,
    )
}

/// The `episodes` table (without the `run` partition column).
pub fn episodes_schema() -> SchemaRef {
    use DataType::*;
    Arc::new(Schema::new(vec![
        field("episode_id", Utf8, false),
        field("file", Utf8, false),
        field("method", Utf8, false),
        field("planner", Utf8, false),
        field("model", Utf8, true),
        field("target", Utf8, true),
        field("level", Int32, true),
        field("scene", Utf8, false),
        field("source", Utf8, false),
        field("lineage", Utf8, true),
        field("complete", Boolean, false),
        field("success", Boolean, true),
        field("termination", Utf8, true),
        field("root_cause", Utf8, true),
        field("root_cause_detail", Utf8, true),
        field("planner_finding", Utf8, true),
        field("steps", Int32, false),
        field("replans", Int32, false),
        field("clearing_actions", Int32, false),
        field("grasp_attempts", Int32, false),
        field("invalid_replies", Int32, false),
        field("first_failure_step", Int32, true),
        field("max_lift_m", Float64, true),
        field("hold_time_s", Float64, true),
        field("episode_time_s", Float64, false),
        field("vlm_calls", Int32, false),
        field("vlm_latency_total_s", Float64, false),
        field("vlm_latency_median_s", Float64, true),
        field("vlm_latency_max_s", Float64, true),
        field("prompt_tokens", Int64, false),
        field("completion_tokens", Int64, false),
        field("total_tokens", Int64, false),
        field("cache_hits", Int32, false),
        field("wall_time_s", Float64, false),
    ]))
}

/// The `steps` table (without the `run` partition column).
pub fn steps_schema() -> SchemaRef {
    use DataType::*;
    Arc::new(Schema::new(vec![
        field("episode_id", Utf8, false),
        field("method", Utf8, false),
        field("target", Utf8, true),
        field("level", Int32, true),
        field("scene", Utf8, false),
        field("step", Int32, false),
        field("action", Utf8, true),
        field("args", Utf8, true),
        field("valid", Boolean, false),
        field("error_code", Utf8, true),
        field("feedback_code", Utf8, true),
        field("server_code", Utf8, true),
        field("success", Boolean, false),
        list_of_strings("labels"),
        field("target_displacement_m", Float64, true),
        field("obstacle_displacement_m", Float64, true),
        field("obstacle_rise_m", Float64, true),
        field("clearance_before_m", Float64, true),
        field("clearance_after_m", Float64, true),
        field("target_lift_m", Float64, true),
        field("finger_contacts_max", Int32, true),
        list_of_strings("knocked_out"),
        field("max_target_lift_m", Float64, true),
        field("obstacle_contact_ticks", Int32, true),
        list_of_strings("contacted_obstacles"),
        field("knockout_object", Utf8, true),
        field("knockout_onset_s", Float64, true),
        field("knockout_phase", Utf8, true),
        field("knockout_mover", Utf8, true),
        field("knockout_mover_name", Utf8, true),
        field("knockout_force_n", Float64, true),
        field("knockout_target_state", Utf8, true),
        field("lift_kind", Utf8, true),
        field("vlm_called", Boolean, false),
        field("latency_s", Float64, true),
        field("prompt_tokens", Int64, true),
        field("completion_tokens", Int64, true),
        field("total_tokens", Int64, true),
        field("cache", Utf8, false),
        field("response_source", Utf8, false),
        field("duration_s", Float64, false),
    ]))
}

fn strs<'a>(v: impl Iterator<Item = &'a str>) -> ArrayRef {
    let mut b = StringBuilder::new();
    v.for_each(|s| b.append_value(s));
    Arc::new(b.finish())
}
fn opt_strs<'a>(v: impl Iterator<Item = Option<&'a str>>) -> ArrayRef {
    let mut b = StringBuilder::new();
    v.for_each(|s| b.append_option(s));
    Arc::new(b.finish())
}
fn i32s(v: impl Iterator<Item = Option<i32>>) -> ArrayRef {
    let mut b = Int32Builder::new();
    v.for_each(|x| b.append_option(x));
    Arc::new(b.finish())
}
fn i64s(v: impl Iterator<Item = Option<i64>>) -> ArrayRef {
    let mut b = Int64Builder::new();
    v.for_each(|x| b.append_option(x));
    Arc::new(b.finish())
}
fn f64s(v: impl Iterator<Item = Option<f64>>) -> ArrayRef {
    let mut b = Float64Builder::new();
    v.for_each(|x| b.append_option(x));
    Arc::new(b.finish())
}
fn bools(v: impl Iterator<Item = bool>) -> ArrayRef {
    let mut b = BooleanBuilder::new();
    v.for_each(|x| b.append_value(x));
    Arc::new(b.finish())
}
fn opt_bools(v: impl Iterator<Item = Option<bool>>) -> ArrayRef {
    let mut b = BooleanBuilder::new();
    v.for_each(|x| b.append_option(x));
    Arc::new(b.finish())
}
fn lists<'a>(v: impl Iterator<Item = &'a [String]>) -> ArrayRef {
    let mut b = ListBuilder::new(StringBuilder::new());
    for items in v {
        for s in items {
            b.values().append_value(s);
        }
        b.append(true);
    }
    Arc::new(b.finish())
}

fn episodes_batch(
    rows: &[EpisodeRow],
) -> std::result::Result<RecordBatch, arrow::error::ArrowError> {
    let r = || rows.iter();
    RecordBatch::try_new(
        episodes_schema(),
        vec![
            strs(r().map(|e| e.episode_id.as_str())),
            strs(r().map(|e| e.file.as_str())),
            strs(r().map(|e| e.method.as_str())),
            strs(r().map(|e| e.planner.as_str())),
            opt_strs(r().map(|e| e.model.as_deref())),
            opt_strs(r().map(|e| e.target.as_deref())),
            i32s(r().map(|e| e.level)),
            strs(r().map(|e| e.scene.as_str())),
            strs(r().map(|e| e.source.as_str())),
            opt_strs(r().map(|e| e.lineage.as_deref())),
            bools(r().map(|e| e.complete)),
            opt_bools(r().map(|e| e.success)),
            opt_strs(r().map(|e| e.termination.as_deref())),
            opt_strs(r().map(|e| e.root_cause.as_deref())),
            opt_strs(r().map(|e| e.root_cause_detail.as_deref())),
            opt_strs(r().map(|e| e.planner_finding.as_deref())),
            i32s(r().map(|e| Some(e.steps))),
            i32s(r().map(|e| Some(e.replans))),
            i32s(r().map(|e| Some(e.clearing_actions))),
            i32s(r().map(|e| Some(e.grasp_attempts))),
            i32s(r().map(|e| Some(e.invalid_replies))),
            i32s(r().map(|e| e.first_failure_step)),
            f64s(r().map(|e| e.max_lift_m)),
            f64s(r().map(|e| e.hold_time_s)),
            f64s(r().map(|e| Some(e.episode_time_s))),
            i32s(r().map(|e| Some(e.vlm_calls))),
            f64s(r().map(|e| Some(e.vlm_latency_total_s))),
            f64s(r().map(|e| e.vlm_latency_median_s)),
            f64s(r().map(|e| e.vlm_latency_max_s)),
            i64s(r().map(|e| Some(e.prompt_tokens))),
            i64s(r().map(|e| Some(e.completion_tokens))),
            i64s(r().map(|e| Some(e.total_tokens))),
            i32s(r().map(|e| Some(e.cache_hits))),
            f64s(r().map(|e| Some(e.wall_time_s))),
        ],
    )
}

fn steps_batch(rows: &[StepRow]) -> std::result::Result<RecordBatch, arrow::error::ArrowError> {
    let r = || rows.iter();
    RecordBatch::try_new(
        steps_schema(),
        vec![
            strs(r().map(|s| s.episode_id.as_str())),
            strs(r().map(|s| s.method.as_str())),
            opt_strs(r().map(|s| s.target.as_deref())),
            i32s(r().map(|s| s.level)),
            strs(r().map(|s| s.scene.as_str())),
            i32s(r().map(|s| Some(s.step))),
            opt_strs(r().map(|s| s.action.as_deref())),
            opt_strs(r().map(|s| s.args.as_deref())),
            bools(r().map(|s| s.valid)),
            opt_strs(r().map(|s| s.error_code.as_deref())),
            opt_strs(r().map(|s| s.feedback_code.as_deref())),
            opt_strs(r().map(|s| s.server_code.as_deref())),
            bools(r().map(|s| s.success)),
            lists(r().map(|s| s.labels.as_slice())),
            f64s(r().map(|s| s.target_displacement_m)),
            f64s(r().map(|s| s.obstacle_displacement_m)),
            f64s(r().map(|s| s.obstacle_rise_m)),
            f64s(r().map(|s| s.clearance_before_m)),
            f64s(r().map(|s| s.clearance_after_m)),
            f64s(r().map(|s| s.target_lift_m)),
            i32s(r().map(|s| s.finger_contacts_max)),
            lists(r().map(|s| s.knocked_out.as_slice())),
            f64s(r().map(|s| s.max_target_lift_m)),
            i32s(r().map(|s| s.obstacle_contact_ticks)),
            lists(r().map(|s| s.contacted_obstacles.as_slice())),
            opt_strs(r().map(|s| s.knockout_object.as_deref())),
            f64s(r().map(|s| s.knockout_onset_s)),
            opt_strs(r().map(|s| s.knockout_phase.as_deref())),
            opt_strs(r().map(|s| s.knockout_mover.as_deref())),
            opt_strs(r().map(|s| s.knockout_mover_name.as_deref())),
            f64s(r().map(|s| s.knockout_force_n)),
            opt_strs(r().map(|s| s.knockout_target_state.as_deref())),
            opt_strs(r().map(|s| s.lift_kind.as_deref())),
            bools(r().map(|s| s.vlm_called)),
            f64s(r().map(|s| s.latency_s)),
            i64s(r().map(|s| s.prompt_tokens)),
            i64s(r().map(|s| s.completion_tokens)),
            i64s(r().map(|s| s.total_tokens)),
            strs(r().map(|s| s.cache.as_str())),
            strs(r().map(|s| s.response_source.as_str())),
            f64s(r().map(|s| Some(s.duration_s))),
        ],
    )
}

/// A file left out of the dataset and why.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Skipped {
    pub file: PathBuf,
    pub reason: String,
}

/// What `dataset.json` records about one run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunSummary {
    pub name: String,
    pub episodes: u64,
    pub steps: u64,
    /// Episodes without an outcome, or with damage (truncated files).
    pub incomplete: u64,
    pub skipped: Vec<Skipped>,
    /// The run directory that the `file` column is relative to, as it was
    /// when exported (episode pages read the recordings from there).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub root: Option<PathBuf>,
}

/// `dataset.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetManifest {
    pub format: String,
    pub version: u32,
    pub created_by: String,
    /// The version of the taxonomy's rules (0: written before versions were recorded).
    #[serde(default)]
    pub taxonomy_version: u32,
    pub taxonomy: TaxonomyConfig,
    pub runs: Vec<RunSummary>,
}

impl DatasetManifest {
    pub fn episodes(&self) -> u64 {
        self.runs.iter().map(|r| r.episodes).sum()
    }
    pub fn steps(&self) -> u64 {
        self.runs.iter().map(|r| r.steps).sum()
    }
}

/// Reads `DATASET/dataset.json`, with a clear error when DATASET is not a dataset.
pub fn read_manifest(dataset: &Path) -> Result<DatasetManifest> {
    let path = dataset.join(MANIFEST);
    if !path.exists() {
        return Err(AnalyzeError::Input {
            path: dataset.to_path_buf(),
            message: "not a cleartrace dataset (no dataset.json); create one with `cleartrace analyze export RUNS... -o DATASET`".into(),
        });
    }
    let text = cleartrace_record::durable::read_bounded_text(
        &path,
        DATASET_MANIFEST_MAX_BYTES,
        "dataset manifest",
    )
    .map_err(|e| AnalyzeError::Input {
        path: path.clone(),
        message: crate::error::without_path(&e.to_string(), &path),
    })?;
    let m: DatasetManifest = serde_json::from_str(&text).map_err(|e| AnalyzeError::Input {
        path: path.clone(),
        message: format!("invalid dataset manifest: {e}"),
    })?;
    if m.format != "cleartrace-dataset" || m.version > DATASET_VERSION {
        return Err(AnalyzeError::Input {
            path,
            message: format!("dataset format {} version {} is not readable by this build (reads version {DATASET_VERSION})", m.format, m.version),
        });
    }
    Ok(m)
}

/// Largest `dataset.json` read, in bytes.
pub const DATASET_MANIFEST_MAX_BYTES: u64 = 64 << 20;

/// A run directory name that is a safe hive partition value.
pub fn partition_name(name: &str) -> String {
    let s: String = name
        .chars()
        .map(|c| {
            if c.is_ascii_alphanumeric() || matches!(c, '-' | '_' | '.') {
                c
            } else {
                '_'
            }
        })
        .collect();
    let s = if s.is_empty() || s.starts_with('.') {
        format!("run_{s}")
    } else {
        s
    };
    // Only ASCII is left: any byte boundary is a character boundary.
    let max = cleartrace_schemas::FILE_NAME_MAX_BYTES - "run=".len();
    s[..s.len().min(max)].to_string()
}

struct Table {
    path: PathBuf,
    writer: Option<ArrowWriter<File>>,
    schema: SchemaRef,
}

impl Table {
    fn create(dir: &Path, schema: SchemaRef) -> Result<Table> {
        fs::create_dir_all(dir).map_err(|e| AnalyzeError::io(dir, e))?;
        let path = dir.join("part-0.parquet");
        let file = File::create(&path).map_err(|e| AnalyzeError::io(&path, e))?;
        let props = WriterProperties::builder()
            .set_compression(Compression::ZSTD(
                ZstdLevel::try_new(3).expect("zstd level 3 is valid"),
            ))
            .set_created_by(format!("cleartrace {}", env!("CARGO_PKG_VERSION")))
            .build();
        let writer = ArrowWriter::try_new(file, schema.clone(), Some(props))
            .map_err(|e| AnalyzeError::parquet(&path, e))?;
        Ok(Table {
            path,
            writer: Some(writer),
            schema,
        })
    }

    fn write(
        &mut self,
        batch: std::result::Result<RecordBatch, arrow::error::ArrowError>,
    ) -> Result<()> {
        let batch = batch.map_err(|e| AnalyzeError::parquet(&self.path, e))?;
        debug_assert_eq!(batch.schema(), self.schema);
        let w = self.writer.as_mut().expect("table is open");
        w.write(&batch)
            .map_err(|e| AnalyzeError::parquet(&self.path, e))
    }

    fn close(&mut self) -> Result<()> {
        if let Some(w) = self.writer.take() {
            w.close()
                .map_err(|e| AnalyzeError::parquet(&self.path, e))?;
        }
        Ok(())
    }
}

/// Writes a dataset run by run. Rows are buffered into batches; memory stays
/// bounded by the batch sizes whatever the corpus size. The dataset appears
/// at its path only when [`DatasetWriter::finish`] succeeds; until then it is
/// built in a sibling directory, so an interrupted export never leaves a
/// half-written dataset where a good one was.
pub struct DatasetWriter {
    out: PathBuf,
    staging: PathBuf,
    /// Held from create to drop: one export per dataset path.
    _lock: DirLock,
    taxonomy: TaxonomyConfig,
    /// Appending: the runs already in the dataset, kept as they are.
    existing: Option<Vec<RunSummary>>,
    runs: Vec<RunSummary>,
    current: Option<(Table, Table)>,
    episodes: Vec<EpisodeRow>,
    steps: Vec<StepRow>,
}

impl DatasetWriter {
    /// Prepares to write a dataset at `out`. An existing directory is only
    /// replaced if it is a cleartrace dataset (it has `dataset.json`) or empty.
    pub fn create(out: &Path, taxonomy: TaxonomyConfig) -> Result<DatasetWriter> {
        if out.exists() {
            let is_dataset = out.join(MANIFEST).is_file();
            let empty = fs::read_dir(out)
                .map_err(|e| AnalyzeError::io(out, e))?
                .next()
                .is_none();
            if !is_dataset && !empty {
                return Err(AnalyzeError::Input {
                    path: out.to_path_buf(),
                    message: "exists and is not a cleartrace dataset; refusing to replace it (choose another -o)".into(),
                });
            }
        }
        let Some(name) = out.file_name().map(|n| n.to_string_lossy().into_owned()) else {
            return Err(AnalyzeError::Input {
                path: out.to_path_buf(),
                message: "the dataset needs a directory of its own (for example -o dataset)".into(),
            });
        };
        let staging = out.with_file_name(format!(".{name}.partial-{}", std::process::id()));
        let parent = durable::parent_dir(&staging).to_path_buf();
        fs::create_dir_all(&parent).map_err(|e| AnalyzeError::io(&parent, e))?;
        // The dataset directory is replaced as a whole, so its lock lives beside it.
        let lock =
            DirLock::acquire_file(&parent.join(format!(".{name}.lock")), out).map_err(|e| {
                AnalyzeError::Input {
                    path: out.to_path_buf(),
                    message: crate::error::without_path(&e.to_string(), out),
                }
            })?;
        restore_and_clean_staging(&parent, &name, out)?;
        fs::create_dir_all(&staging).map_err(|e| AnalyzeError::io(&staging, e))?;
        Ok(DatasetWriter {
            out: out.to_path_buf(),
            staging,
            _lock: lock,
            taxonomy,
            existing: None,
            runs: Vec::new(),
            current: None,
            episodes: Vec::new(),
            steps: Vec::new(),
        })
    }

    /// Prepares to add runs to the dataset at `out` without rewriting the
    /// runs already there. The new dataset is built beside the old one, as a
    /// full export builds it: a tree of hard links to the existing Parquet
    /// files (a copy where the file system has no hard links), the new
    /// partitions and a new `dataset.json`, put in place with the same
    /// atomic exchange. Any reader of the directory (pyarrow, DuckDB, Polars,
    /// this crate) sees the dataset before or after the append, never a mix,
    /// and a failed or killed append leaves nothing behind at `out`. The rows
    /// are derived with the dataset's own taxonomy thresholds.
    pub fn append(out: &Path) -> Result<DatasetWriter> {
        let Some(name) = out.file_name().map(|n| n.to_string_lossy().into_owned()) else {
            return Err(AnalyzeError::Input {
                path: out.to_path_buf(),
                message: "not a dataset directory".into(),
            });
        };
        let parent = durable::parent_dir(out).to_path_buf();
        // The same lock as a full export: appends and exports take turns.
        let lock =
            DirLock::acquire_file(&parent.join(format!(".{name}.lock")), out).map_err(|e| {
                AnalyzeError::Input {
                    path: out.to_path_buf(),
                    message: crate::error::without_path(&e.to_string(), out),
                }
            })?;
        restore_and_clean_staging(&parent, &name, out)?;
        let manifest = read_manifest(out)?;
        // One dataset, one set of rules and one table layout.
        if manifest.taxonomy_version != crate::taxonomy::TAXONOMY_VERSION {
            return Err(AnalyzeError::Input {
                path: out.to_path_buf(),
                message: format!(
                    "the dataset was exported with taxonomy version {} and this build's is {}: export its runs anew (without --append) to add runs",
                    manifest.taxonomy_version,
                    crate::taxonomy::TAXONOMY_VERSION
                ),
            });
        }
        let staging = parent.join(format!(".{name}.partial-{}", std::process::id()));
        let writer = DatasetWriter {
            out: out.to_path_buf(),
            staging,
            _lock: lock,
            taxonomy: manifest.taxonomy.clone(),
            existing: Some(manifest.runs.clone()),
            runs: Vec::new(),
            current: None,
            episodes: Vec::new(),
            steps: Vec::new(),
        };
        // Only the partitions the manifest lists: what an older build's
        // killed append left inside the dataset is not carried over.
        fs::create_dir_all(&writer.staging).map_err(|e| AnalyzeError::io(&writer.staging, e))?;
        for table in ["episodes", "steps"] {
            let dir = writer.staging.join(table);
            fs::create_dir_all(&dir).map_err(|e| AnalyzeError::io(&dir, e))?;
            for run in &manifest.runs {
                let part = format!("run={}", run.name);
                let from = out.join(table).join(&part);
                if from.is_dir() {
                    link_tree(&from, &dir.join(&part))?;
                }
            }
        }
        Ok(writer)
    }

    /// The thresholds the rows are derived with.
    pub fn taxonomy(&self) -> &TaxonomyConfig {
        &self.taxonomy
    }

    /// Starts a new run (a hive partition). Two runs may not share a name.
    pub fn begin_run(&mut self, name: &str) -> Result<()> {
        self.end_run()?;
        let part = partition_name(name);
        // Case-insensitive file systems would put `Run` and `run` in one directory.
        if let Some(r) = self
            .existing
            .iter()
            .flatten()
            .find(|r| r.name.eq_ignore_ascii_case(&part))
        {
            return Err(AnalyzeError::Input {
                path: self.out.clone(),
                message: format!(
                    "already holds a run named `{}`; give the new one another name (--run-name)",
                    r.name
                ),
            });
        }
        if self.runs.iter().any(|r| r.name.eq_ignore_ascii_case(&part)) {
            return Err(AnalyzeError::Input {
                path: PathBuf::from(name),
                message: format!("two runs are named `{part}`; run names (directory names) must be unique in a dataset"),
            });
        }
        let episodes = Table::create(
            &self.staging.join("episodes").join(format!("run={part}")),
            episodes_schema(),
        )?;
        let steps = Table::create(
            &self.staging.join("steps").join(format!("run={part}")),
            steps_schema(),
        )?;
        self.current = Some((episodes, steps));
        self.runs.push(RunSummary {
            name: part,
            episodes: 0,
            steps: 0,
            incomplete: 0,
            skipped: Vec::new(),
            root: None,
        });
        Ok(())
    }

    /// Records the directory the current run's `file` column is relative to.
    pub fn set_run_root(&mut self, root: &Path) {
        if let Some(run) = self.runs.last_mut() {
            run.root = Some(root.to_path_buf());
        }
    }

    /// Adds one episode and its steps to the current run.
    pub fn push(&mut self, episode: EpisodeRow, steps: Vec<StepRow>) -> Result<()> {
        let run = self.runs.last_mut().expect("begin_run before push");
        run.episodes += 1;
        run.steps += steps.len() as u64;
        run.incomplete += u64::from(!episode.complete);
        self.episodes.push(episode);
        self.steps.extend(steps);
        if self.episodes.len() >= EPISODE_BATCH {
            self.flush_episodes()?;
        }
        if self.steps.len() >= STEP_BATCH {
            self.flush_steps()?;
        }
        Ok(())
    }

    /// Records a file that could not be read.
    pub fn skip(&mut self, file: PathBuf, reason: String) {
        if let Some(run) = self.runs.last_mut() {
            run.skipped.push(Skipped { file, reason });
        }
    }

    fn flush_episodes(&mut self) -> Result<()> {
        if let (Some((t, _)), false) = (self.current.as_mut(), self.episodes.is_empty()) {
            t.write(episodes_batch(&self.episodes))?;
            self.episodes.clear();
        }
        Ok(())
    }

    fn flush_steps(&mut self) -> Result<()> {
        if let (Some((_, t)), false) = (self.current.as_mut(), self.steps.is_empty()) {
            t.write(steps_batch(&self.steps))?;
            self.steps.clear();
        }
        Ok(())
    }

    fn end_run(&mut self) -> Result<()> {
        self.flush_episodes()?;
        self.flush_steps()?;
        if let Some((mut e, mut s)) = self.current.take() {
            e.close()?;
            s.close()?;
        }
        Ok(())
    }

    /// Closes the tables, writes `dataset.json` and moves the dataset into place.
    pub fn finish(mut self) -> Result<DatasetManifest> {
        self.end_run()?;
        let appending = self.existing.is_some();
        let mut runs = self.existing.take().unwrap_or_default();
        runs.append(&mut self.runs);
        let manifest = DatasetManifest {
            format: "cleartrace-dataset".into(),
            version: DATASET_VERSION,
            created_by: format!("cleartrace {}", env!("CARGO_PKG_VERSION")),
            taxonomy_version: crate::taxonomy::TAXONOMY_VERSION,
            taxonomy: self.taxonomy.clone(),
            runs,
        };
        let path = self.staging.join(MANIFEST);
        let text = serde_json::to_string_pretty(&manifest).expect("manifest serialises");
        fs::write(&path, text + "\n").map_err(|e| AnalyzeError::io(&path, e))?;
        // Everything on disk before the swap, so that a power loss right
        // after it cannot leave an empty dataset in place of the old one.
        let record = |e: cleartrace_record::RecordError| AnalyzeError::Input {
            path: self.out.clone(),
            message: e.to_string(),
        };
        durable::sync_tree(&self.staging).map_err(record)?;
        let hook = if appending { "append" } else { "export" };
        cleartrace_record::test_hook(&format!("{hook}-before-swap"));
        cleartrace_record::test_fail(&format!("{hook}-before-swap"))
            .map_err(|e| AnalyzeError::io(&self.out, e))?;
        // One atomic exchange: the path holds the old or the new dataset at
        // every moment; the old one is deleted only once the new one is there.
        let old = durable::replace_dir(&self.staging, &self.out).map_err(record)?;
        durable::sync_dir(durable::parent_dir(&self.out)).map_err(record)?;
        cleartrace_record::test_hook(&format!("{hook}-after-swap"));
        if let Some(old) = old {
            fs::remove_dir_all(&old).map_err(|e| AnalyzeError::io(&old, e))?;
        }
        Ok(manifest)
    }
}

/// Before a new export or append: puts back a dataset that an exchange
/// without `RENAME_EXCHANGE`, interrupted between its two renames, left
/// beside `out`, and removes the staging directories of killed exports
/// and appends (never the dataset at `out`).
fn restore_and_clean_staging(parent: &Path, name: &str, out: &Path) -> Result<()> {
    let prefix = format!(".{name}.partial-");
    if !out.exists() {
        if let Ok(rd) = fs::read_dir(parent) {
            for e in rd.flatten() {
                let n = e.file_name().to_string_lossy().into_owned();
                if n.starts_with(&prefix)
                    && n.ends_with(".old")
                    && e.path().join(MANIFEST).is_file()
                {
                    fs::rename(e.path(), out).map_err(|err| AnalyzeError::io(out, err))?;
                    break;
                }
            }
        }
    }
    if let Ok(rd) = fs::read_dir(parent) {
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with(&prefix)
                && e.file_type().is_ok_and(|t| t.is_dir())
            {
                fs::remove_dir_all(e.path()).map_err(|err| AnalyzeError::io(&e.path(), err))?;
            }
        }
    }
    // Staging directories that appends of earlier builds made inside the dataset.
    if let Ok(rd) = fs::read_dir(out) {
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with(".append-") {
                fs::remove_dir_all(e.path()).map_err(|err| AnalyzeError::io(&e.path(), err))?;
            }
        }
    }
    Ok(())
}

/// Mirrors the directory `from` at `to` with hard links to its files (their
/// content is never written again), copying where the file system has no
/// hard links. Symbolic links and special files are not followed.
fn link_tree(from: &Path, to: &Path) -> Result<()> {
    fs::create_dir_all(to).map_err(|e| AnalyzeError::io(to, e))?;
    for e in fs::read_dir(from).map_err(|e| AnalyzeError::io(from, e))? {
        let e = e.map_err(|err| AnalyzeError::io(from, err))?;
        let (src, dst) = (e.path(), to.join(e.file_name()));
        let t = e.file_type().map_err(|err| AnalyzeError::io(&src, err))?;
        if t.is_dir() {
            link_tree(&src, &dst)?;
        } else if t.is_file() && fs::hard_link(&src, &dst).is_err() {
            fs::copy(&src, &dst).map_err(|err| AnalyzeError::io(&dst, err))?;
        }
    }
    Ok(())
}

impl Drop for DatasetWriter {
    fn drop(&mut self) {
        // Not finished (or finished: the old dataset is here): nothing of it may remain.
        if self.staging.exists() {
            let _ = fs::remove_dir_all(&self.staging);
        }
    }
}

/// One run to export: its name (the partition value) and its episode files.
#[derive(Debug, Clone)]
pub struct RunInput {
    pub name: String,
    /// Directory the `file` column is relative to.
    pub root: PathBuf,
    pub files: Vec<PathBuf>,
}

/// How to export.
pub struct ExportOptions<'a> {
    pub jobs: usize,
    pub taxonomy: TaxonomyConfig,
    /// Called once per file read (for progress bars).
    pub on_file: Option<&'a (dyn Fn() + Sync)>,
}

/// Reads every episode of every run (in parallel, `jobs` files at a time, in
/// file order) and writes the dataset. Files that are not readable episodes
/// are skipped and listed in `dataset.json`; truncated files contribute
/// their complete steps and are marked `complete = false`.
pub fn export(runs: &[RunInput], out: &Path, opts: &ExportOptions<'_>) -> Result<DatasetManifest> {
    let writer = DatasetWriter::create(out, opts.taxonomy.clone())?;
    write_runs(writer, runs, opts)
}

/// Adds `runs` to the dataset at `out` as new partitions, leaving the runs
/// already there untouched ([`DatasetWriter::append`]). `opts.taxonomy` must
/// be the dataset's own (the rows of one dataset share their thresholds).
pub fn export_append(
    runs: &[RunInput],
    out: &Path,
    opts: &ExportOptions<'_>,
) -> Result<DatasetManifest> {
    let writer = DatasetWriter::append(out)?;
    if writer.taxonomy() != &opts.taxonomy {
        return Err(AnalyzeError::Input {
            path: out.to_path_buf(),
            message: "was derived with other taxonomy thresholds than the ones given; append with the dataset's own (leave out --taxonomy-config, or give the one it was made with)".into(),
        });
    }
    write_runs(writer, runs, opts)
}

fn write_runs(
    mut writer: DatasetWriter,
    runs: &[RunInput],
    opts: &ExportOptions<'_>,
) -> Result<DatasetManifest> {
    let jobs = opts.jobs.max(1);
    for run in runs {
        writer.begin_run(&run.name)?;
        writer.set_run_root(&run.root);
        // Windows of files keep memory bounded and the output in file order.
        for window in run.files.chunks(jobs * 4) {
            let results = parallel_rows(window, &run.root, jobs, &opts.taxonomy, opts.on_file);
            for (file, r) in window.iter().zip(results) {
                match r {
                    Ok((e, s)) => writer.push(e, s)?,
                    Err(reason) => writer.skip(file.clone(), reason),
                }
            }
        }
    }
    // Files given but none readable: keep whatever dataset is at `out` (the
    // staging directory is removed on drop). Runs with no files at all (the
    // run of a shard that got no scene) are written, as empty runs.
    let given: usize = runs.iter().map(|r| r.files.len()).sum();
    if given > 0 && writer.runs.iter().all(|r| r.episodes == 0) {
        let skipped: Vec<String> = writer
            .runs
            .iter()
            .flat_map(|r| r.skipped.iter())
            .take(3)
            .map(|s| format!("{}: {}", s.file.display(), s.reason))
            .collect();
        return Err(AnalyzeError::Input {
            path: runs.first().map(|r| r.root.clone()).unwrap_or_default(),
            message: format!(
                "no readable episodes; nothing was written{}",
                if skipped.is_empty() {
                    String::new()
                } else {
                    format!(" ({})", skipped.join("; "))
                }
            ),
        });
    }
    writer.finish()
}

type Rows = std::result::Result<(EpisodeRow, Vec<StepRow>), String>;

fn parallel_rows(
    files: &[PathBuf],
    root: &Path,
    jobs: usize,
    cfg: &TaxonomyConfig,
    on_file: Option<&(dyn Fn() + Sync)>,
) -> Vec<Rows> {
    cleartrace_record::parallel::map(files, jobs, |path| -> Rows {
        // A bug triggered by one file must not take the export down.
        let r = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            cleartrace_record::read_episode(path)
                .map_err(|e| e.to_string())
                .map(|ep| {
                    let rel = path
                        .strip_prefix(root)
                        .unwrap_or(path)
                        .to_string_lossy()
                        .replace('\\', "/");
                    episode_rows(&ep, &rel, cfg)
                })
        }))
        .unwrap_or_else(|_| {
            Err("internal error while reading this file (please report it)".into())
        });
        if let Some(f) = on_file {
            f();
        }
        r
    })
}
