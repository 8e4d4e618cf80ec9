//! The aggregations behind a report, as Polars lazy queries over the
//! dataset's Parquet files. Each query returns plain rows; the statistics and
//! the rendering work on those.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use polars::prelude::*;
use polars_core::query_result::QueryResult;

use crate::dataset::{read_manifest, DatasetManifest};
use crate::error::{AnalyzeError, Result};

/// An opened dataset: its manifest and lazy scans of its two tables.
pub struct Dataset {
    pub path: PathBuf,
    pub manifest: DatasetManifest,
}

fn scan(dir: &Path) -> PolarsResult<LazyFrame> {
    let mut hive = HiveOptions::new_enabled();
    // Run names such as `20261213T101500Z` must stay strings.
    hive.schema = Some(Arc::new(Schema::from_iter([Field::new(
        "run".into(),
        DataType::String,
    )])));
    let args = ScanArgsParquet {
        hive_options: hive,
        ..Default::default()
    };
    let glob = format!("{}/**/*.parquet", dir.to_string_lossy());
    LazyFrame::scan_parquet(PlRefPath::new(glob.as_str()), args)
}

/// The detail of a root cause that has none, in the detail table.
pub const NO_DETAIL: &str = "(no detail)";

/// Episodes that count in success rates: all but infrastructure errors
/// and episodes of unknown success.
fn counted() -> Expr {
    not_infrastructure().and(col("success").is_not_null())
}

fn not_infrastructure() -> Expr {
    col("root_cause")
        .is_null()
        .or(col("root_cause").neq(lit("infrastructure_error")))
}

impl Dataset {
    pub fn open(path: &Path) -> Result<Dataset> {
        let manifest = read_manifest(path)?;
        Ok(Dataset {
            path: path.to_path_buf(),
            manifest,
        })
    }

    fn err(&self, e: PolarsError) -> AnalyzeError {
        AnalyzeError::query(&self.path, e)
    }

    /// A lazy scan of `episodes` (with the `run` column).
    pub fn episodes(&self) -> Result<LazyFrame> {
        let lf = scan(&self.path.join("episodes")).map_err(|e| self.err(e))?;
        Ok(lf.filter(self.listed_runs()))
    }

    /// A lazy scan of `steps` (with the `run` column).
    pub fn steps(&self) -> Result<LazyFrame> {
        let lf = scan(&self.path.join("steps")).map_err(|e| self.err(e))?;
        Ok(lf.filter(self.listed_runs()))
    }

    /// Rows of the runs `dataset.json` lists: a partition that a killed
    /// append moved in before it could list it is not part of the dataset.
    fn listed_runs(&self) -> Expr {
        self.manifest
            .runs
            .iter()
            .map(|r| col("run").eq(lit(r.name.clone())))
            .reduce(|a, b| a.or(b))
            .unwrap_or_else(|| lit(false))
    }

    fn collect(&self, lf: LazyFrame) -> Result<DataFrame> {
        lf.collect().map_err(|e| self.err(e))
    }

    /// [`Self::collect`] on Polars' streaming engine, which holds a batch
    /// of rows at a time rather than every column the query reads: for the
    /// aggregations over all steps that it runs natively (counts, sums,
    /// minima; not medians).
    fn collect_streaming(&self, lf: LazyFrame) -> Result<DataFrame> {
        match lf.collect_with_engine(Engine::Streaming) {
            Ok(QueryResult::Single(df)) => Ok(df),
            Ok(QueryResult::Multiple(_)) => Err(AnalyzeError::Query {
                path: self.path.clone(),
                message: "the streaming engine returned several frames for one query".into(),
            }),
            Err(e) => Err(self.err(e)),
        }
    }

    /// Episode counts and successes by (target, level, method).
    pub fn success_cells(&self) -> Result<Vec<Cell>> {
        let df = self.collect(
            self.episodes()?
                .filter(counted())
                .group_by([col("target"), col("level"), col("method")])
                .agg([
                    len().cast(DataType::Int64).alias("n"),
                    col("success").cast(DataType::Int64).sum().alias("k"),
                ]),
        )?;
        let (t, l, m, n, k) = (
            strs(&df, "target")?,
            ints(&df, "level")?,
            strs(&df, "method")?,
            ints(&df, "n")?,
            ints(&df, "k")?,
        );
        let mut out: Vec<Cell> = (0..df.height())
            .map(|i| Cell {
                target: t[i].clone(),
                level: l[i] as i32,
                method: m[i].clone(),
                n: n[i] as u64,
                k: k[i] as u64,
            })
            .collect();
        out.sort_by(|a, b| (&a.target, a.level, &a.method).cmp(&(&b.target, b.level, &b.method)));
        Ok(out)
    }

    /// Per-episode outcomes for pairing: (method, level, target, scene, run, episode, success).
    pub fn outcomes(&self) -> Result<Vec<Outcome>> {
        let df = self.collect(
            self.episodes()?
                .filter(counted())
                .select([
                    col("method"),
                    col("level").cast(DataType::Int64),
                    col("target"),
                    col("scene"),
                    col("run"),
                    col("episode_id"),
                    col("success"),
                ])
                .sort(
                    ["method", "scene", "run", "episode_id"],
                    SortMultipleOptions::default(),
                ),
        )?;
        let (mut m, l, mut t, mut s, mut r, mut e) = (
            strs(&df, "method")?,
            ints(&df, "level")?,
            strs(&df, "target")?,
            strs(&df, "scene")?,
            strs(&df, "run")?,
            strs(&df, "episode_id")?,
        );
        let ok = bools(&df, "success")?;
        let take = std::mem::take::<String>;
        Ok((0..df.height())
            .map(|i| Outcome {
                method: take(&mut m[i]),
                level: l[i] as i32,
                target: take(&mut t[i]),
                scene: take(&mut s[i]),
                run: take(&mut r[i]),
                episode_id: take(&mut e[i]),
                success: ok[i],
            })
            .collect())
    }

    /// How many scenes (by scene id) the counted episodes ran.
    pub fn counted_scenes(&self) -> Result<usize> {
        let df = self.collect(
            self.episodes()?
                .filter(counted())
                .group_by([col("scene")])
                .agg([len()]),
        )?;
        Ok(df.height())
    }

    /// Episodes left out of the success rates for an infrastructure error.
    pub fn infrastructure_errors(&self) -> Result<u64> {
        self.count(not_infrastructure().not())
    }

    /// Episodes left out of the success rates because no rule told whether
    /// they succeeded (`success` null).
    pub fn unknown_success(&self) -> Result<u64> {
        self.count(col("success").is_null().and(not_infrastructure()))
    }

    fn count(&self, filter: Expr) -> Result<u64> {
        let df = self.collect(
            self.episodes()?
                .filter(filter)
                .select([len().cast(DataType::Int64).alias("n")]),
        )?;
        Ok(ints(&df, "n")?.first().copied().unwrap_or(0) as u64)
    }

    /// Every counted episode with its first action, and every timed knock-out
    /// step. A dataset exported before taxonomy version 3 has no
    /// `planner_finding` or `knockout_` columns: it gets no diagnosis.
    pub fn diagnosis(&self) -> Result<(Vec<DiagEpisode>, Vec<DiagKnockout>)> {
        if self.manifest.taxonomy_version < 3 {
            return Ok((Vec::new(), Vec::new()));
        }
        let key = ["run", "episode_id"];
        // The robot's first action: an agent's `observe` at the MCP boundary
        // (a tool outside the skills that succeeded) is looked through.
        let skill = cleartrace_schemas::ActionKind::ALL
            .iter()
            .map(|k| col("action").eq(lit(k.as_str())))
            .reduce(|a, b| a.or(b))
            .unwrap_or_else(|| lit(false))
            .fill_null(lit(false));
        let observation_only = col("action")
            .is_not_null()
            .and(col("valid"))
            .and(col("success"))
            .and(skill.not());
        // The action of each episode's lowest step: picked inside each
        // group, not by sorting all steps first, and joined to the episodes
        // by Polars (null where an episode has no such step).
        let firsts = self
            .steps()?
            .filter(observation_only.not())
            .group_by(key.map(col))
            .agg([col("action")
                .get(col("step").arg_min(), false)
                .alias("first_action")]);
        let df = self.collect(
            self.episodes()?
                .filter(counted())
                .select([
                    col("run"),
                    col("episode_id"),
                    col("method"),
                    col("planner"),
                    col("level").cast(DataType::Int64),
                    col("target"),
                    col("success"),
                    col("root_cause"),
                    col("root_cause_detail"),
                    col("planner_finding"),
                    col("steps").cast(DataType::Int64),
                    col("clearing_actions").cast(DataType::Int64),
                ])
                .join(
                    firsts,
                    key.map(col),
                    key.map(col),
                    JoinArgs::new(JoinType::Left),
                )
                .sort(key, SortMultipleOptions::default()),
        )?;
        let (mut r, mut e, mut m, l, mut t) = (
            strs(&df, "run")?,
            strs(&df, "episode_id")?,
            strs(&df, "method")?,
            ints(&df, "level")?,
            strs(&df, "target")?,
        );
        let (ok, mut rc, mut rd, mut pf) = (
            bools(&df, "success")?,
            opt_strs(&df, "root_cause")?,
            opt_strs(&df, "root_cause_detail")?,
            opt_strs(&df, "planner_finding")?,
        );
        let (st, cl) = (ints(&df, "steps")?, ints(&df, "clearing_actions")?);
        let mut pl = strs(&df, "planner")?;
        let mut first = opt_strs(&df, "first_action")?;
        let take = std::mem::take::<String>;
        let episodes: Vec<DiagEpisode> = (0..df.height())
            .map(|i| DiagEpisode {
                run: take(&mut r[i]),
                episode_id: take(&mut e[i]),
                method: take(&mut m[i]),
                planner: take(&mut pl[i]),
                level: l[i] as i32,
                target: take(&mut t[i]),
                success: ok[i],
                root_cause: rc[i].take(),
                root_cause_detail: rd[i].take(),
                planner_finding: pf[i].take(),
                steps: st[i] as i32,
                clearing_actions: cl[i] as i32,
                first_action: first[i].take(),
            })
            .collect();
        let ko = self.collect(
            self.steps()?
                .filter(col("knockout_object").is_not_null())
                .select([
                    col("run"),
                    col("episode_id"),
                    col("method"),
                    col("level").cast(DataType::Int64),
                    col("knockout_object"),
                    col("knockout_phase"),
                    col("knockout_mover"),
                    col("knockout_target_state"),
                ])
                .sort(["run", "episode_id"], SortMultipleOptions::default()),
        )?;
        let (r, e, m, l) = (
            strs(&ko, "run")?,
            strs(&ko, "episode_id")?,
            strs(&ko, "method")?,
            ints(&ko, "level")?,
        );
        let (o, ph, mv, ts) = (
            strs(&ko, "knockout_object")?,
            strs(&ko, "knockout_phase")?,
            strs(&ko, "knockout_mover")?,
            strs(&ko, "knockout_target_state")?,
        );
        let knockouts = (0..ko.height())
            .map(|i| DiagKnockout {
                run: r[i].clone(),
                episode_id: e[i].clone(),
                method: m[i].clone(),
                level: l[i] as i32,
                object: o[i].clone(),
                phase: ph[i].clone(),
                mover: mv[i].clone(),
                target_state: ts[i].clone(),
            })
            .collect();
        Ok((episodes, knockouts))
    }

    /// Failed episodes by (method, level, root cause).
    pub fn root_causes(&self) -> Result<Vec<RootCauseGroup>> {
        let df = self.collect(
            self.episodes()?
                .filter(col("success").not())
                .with_column(col("root_cause").fill_null(lit("unclassified")))
                .group_by([col("method"), col("level"), col("root_cause")])
                .agg([len().cast(DataType::Int64).alias("n")]),
        )?;
        let (m, l, c, n) = (
            strs(&df, "method")?,
            ints(&df, "level")?,
            strs(&df, "root_cause")?,
            ints(&df, "n")?,
        );
        let mut out: Vec<_> = (0..df.height())
            .map(|i| RootCauseGroup {
                method: m[i].clone(),
                level: l[i] as i32,
                root_cause: c[i].clone(),
                n: n[i] as u64,
            })
            .collect();
        out.sort();
        Ok(out)
    }

    /// Failed episodes by (method, level, root cause, detail), for the
    /// episodes whose root cause has a detail.
    pub fn root_cause_details(&self) -> Result<Vec<RootCauseDetailGroup>> {
        let df = self.collect(
            // Every classified failure: one without a detail is counted as
            // such, so that the rows of a root cause add up to its count.
            self.episodes()?
                .filter(col("success").not().and(col("root_cause").is_not_null()))
                .with_column(col("root_cause_detail").fill_null(lit(NO_DETAIL)))
                .group_by([
                    col("method"),
                    col("level"),
                    col("root_cause"),
                    col("root_cause_detail"),
                ])
                .agg([len().cast(DataType::Int64).alias("n")]),
        )?;
        let (m, l, c, d, n) = (
            strs(&df, "method")?,
            ints(&df, "level")?,
            strs(&df, "root_cause")?,
            strs(&df, "root_cause_detail")?,
            ints(&df, "n")?,
        );
        let mut out: Vec<_> = (0..df.height())
            .map(|i| RootCauseDetailGroup {
                method: m[i].clone(),
                level: l[i] as i32,
                root_cause: c[i].clone(),
                detail: d[i].clone(),
                n: n[i] as u64,
            })
            .collect();
        out.sort();
        Ok(out)
    }

    /// Step-error label counts by method.
    pub fn step_labels(&self) -> Result<Vec<LabelCount>> {
        let df = self.collect_streaming(
            explode_labels(
                self.steps()?
                    .select([col("method"), col("labels"), col("vlm_called")]),
            )
            .group_by([col("method"), col("labels")])
            .agg([
                col("vlm_called")
                    .cast(DataType::Int64)
                    .sum()
                    .alias("with_call"),
                len().cast(DataType::Int64).alias("n"),
            ]),
        )?;
        let (m, l, w, n) = (
            strs(&df, "method")?,
            strs(&df, "labels")?,
            ints(&df, "with_call")?,
            ints(&df, "n")?,
        );
        let mut out: Vec<_> = (0..df.height())
            .map(|i| LabelCount {
                method: m[i].clone(),
                label: l[i].clone(),
                with_call: w[i] as u64,
                all: n[i] as u64,
            })
            .collect();
        out.sort();
        Ok(out)
    }

    /// Every episode, in run and episode order.
    pub fn episode_refs(&self) -> Result<Vec<EpisodeRef>> {
        let df = self.collect(
            self.episodes()?
                .select([
                    col("run"),
                    col("episode_id"),
                    col("file"),
                    col("method"),
                    col("target"),
                    col("level").cast(DataType::Int64),
                    col("scene"),
                    col("success"),
                    col("root_cause"),
                    col("root_cause_detail"),
                    col("first_failure_step").cast(DataType::Int64),
                    col("steps").cast(DataType::Int64),
                ])
                .sort(["run", "episode_id"], SortMultipleOptions::default()),
        )?;
        let (run, id, file, m, t) = (
            strs(&df, "run")?,
            strs(&df, "episode_id")?,
            strs(&df, "file")?,
            strs(&df, "method")?,
            strs(&df, "target")?,
        );
        let (l, scene, ok) = (
            ints(&df, "level")?,
            strs(&df, "scene")?,
            opt_bools(&df, "success")?,
        );
        let (cause, detail) = (
            opt_strs(&df, "root_cause")?,
            opt_strs(&df, "root_cause_detail")?,
        );
        let (first, steps) = (opt_ints(&df, "first_failure_step")?, ints(&df, "steps")?);
        Ok((0..df.height())
            .map(|i| EpisodeRef {
                run: run[i].clone(),
                episode_id: id[i].clone(),
                file: file[i].clone(),
                method: m[i].clone(),
                target: t[i].clone(),
                level: l[i] as i32,
                scene: scene[i].clone(),
                success: ok[i],
                root_cause: cause[i].clone(),
                root_cause_detail: detail[i].clone(),
                first_failure_step: first[i].map(|v| v as i32),
                steps: steps[i] as i32,
            })
            .collect())
    }

    /// Each episode's lowest step with each step-error label: the
    /// candidates the report's failure examples are drawn from. `index`
    /// names an episode by its (run, episode id), as the caller numbers
    /// them; an episode it does not know is left out. By label, each
    /// label's candidates in no particular order.
    pub fn label_first_steps(
        &self,
        index: impl Fn(&str, &str) -> Option<usize>,
    ) -> Result<BTreeMap<String, Vec<(usize, i32)>>> {
        let df = self.collect_streaming(
            self.exploded_labels()?
                .group_by([col("labels"), col("run"), col("episode_id")])
                .agg([col("step").min()]),
        )?;
        let (r, e, l, s) = label_rows(&df)?;
        let mut out: BTreeMap<String, Vec<(usize, i32)>> = BTreeMap::new();
        for i in 0..df.height() {
            let (Some(label), Some(episode)) = (
                l.get(i),
                index(r.get(i).unwrap_or(""), e.get(i).unwrap_or("")),
            ) else {
                continue;
            };
            let step = s[i] as i32;
            match out.get_mut(label) {
                Some(v) => v.push((episode, step)),
                None => {
                    out.insert(label.to_string(), vec![(episode, step)]);
                }
            }
        }
        Ok(out)
    }

    /// The step-error labels of some episodes (all of them with `None`),
    /// by episode (run, episode id) and step, each step's labels in name
    /// order.
    pub fn labelled_steps(&self, episodes: Option<&[(&str, &str)]>) -> Result<StepLabels> {
        let lf = match episodes {
            None => self.exploded_labels()?,
            Some(keys) => {
                // Only the episodes asked for, so that a report's few
                // example pages do not build the labels of every step of
                // the dataset: their ids filter the scan before the labels
                // are exploded, and an inner join with their keys keeps the
                // exact pairs.
                let (runs, ids): (Vec<&str>, Vec<&str>) = keys.iter().copied().unzip();
                let ids_in = col("episode_id").is_in(
                    lit(Series::new("ids".into(), ids.clone())).implode(false),
                    false,
                );
                let wanted = DataFrame::new_infer_height(vec![
                    Column::new("run".into(), runs),
                    Column::new("episode_id".into(), ids),
                ])
                .map_err(|e| self.err(e))?
                .lazy()
                .unique(None, UniqueKeepStrategy::Any);
                let key = [col("run"), col("episode_id")];
                labels_of(self.steps()?.filter(ids_in)).join(
                    wanted,
                    key.clone(),
                    key,
                    JoinArgs::new(JoinType::Inner),
                )
            }
        };
        let df = self.collect_streaming(lf)?;
        // Grouped on the columns' own strings: an owned key per episode,
        // not three owned strings per row; the order comes from the maps.
        let (r, e, l, s) = label_rows(&df)?;
        let mut by_episode: std::collections::HashMap<(&str, &str), BTreeMap<i32, Vec<String>>> =
            std::collections::HashMap::new();
        for i in 0..df.height() {
            let key = (r.get(i).unwrap_or(""), e.get(i).unwrap_or(""));
            by_episode
                .entry(key)
                .or_default()
                .entry(s[i] as i32)
                .or_default()
                .push(l.get(i).unwrap_or("").to_string());
        }
        Ok(by_episode
            .into_iter()
            .map(|((run, id), mut steps)| {
                for labels in steps.values_mut() {
                    labels.sort();
                }
                ((run.to_string(), id.to_string()), steps)
            })
            .collect())
    }

    /// One row per (step, label) of the steps with labels: `run`,
    /// `episode_id`, `step` and `labels` (one label).
    fn exploded_labels(&self) -> Result<LazyFrame> {
        Ok(labels_of(self.steps()?))
    }

    /// Per method: planning steps, VLM calls, latency (median, p95, max,
    /// total) and tokens over the steps with a call.
    pub fn planner_costs(&self) -> Result<Vec<Costs>> {
        // The counts, streamed (integers: exact in any order)...
        let steps = self.collect_streaming(
            self.steps()?.group_by([col("method")]).agg([
                len().cast(DataType::Int64).alias("steps"),
                col("vlm_called").cast(DataType::Int64).sum().alias("calls"),
                col("total_tokens")
                    .sum()
                    .cast(DataType::Int64)
                    .alias("tokens"),
                col("total_tokens")
                    .is_not_null()
                    .cast(DataType::Int64)
                    .sum()
                    .alias("with_usage"),
                (col("cache").eq(lit("hit")))
                    .cast(DataType::Int64)
                    .sum()
                    .alias("cache_hits"),
            ]),
        )?;
        // ... and the latencies of the steps with a call, one method's at
        // a time (the streamed scan keeps only their one column): the exact
        // median and 95th percentile need every one, and the total is
        // summed over them in the files' order, in one chunk, so that the
        // same dataset always gives the same bits.
        let m = strs(&steps, "method")?;
        let mut med = Vec::with_capacity(m.len());
        let mut p95 = Vec::with_capacity(m.len());
        let mut max = Vec::with_capacity(m.len());
        let mut tot = Vec::with_capacity(m.len());
        for method in &m {
            let lat = self.collect_streaming(
                self.steps()?
                    .filter(
                        col("method")
                            .eq(lit(method.as_str()))
                            .and(col("vlm_called")),
                    )
                    .select([col("latency_s")]),
            )?;
            let lat = column(&lat, "latency_s", DataType::Float64)?;
            let lat = lat.f64().map_err(|e| wrong_type("latency_s", e))?;
            med.push(lat.median());
            max.push(lat.max());
            tot.push(lat.sum().unwrap_or(0.0));
            p95.push(
                lat.quantile(0.95, QuantileMethod::Linear)
                    .map_err(|e| self.err(e))?,
            );
        }
        let (s, c, tok, wu, ch) = (
            ints(&steps, "steps")?,
            ints(&steps, "calls")?,
            ints(&steps, "tokens")?,
            ints(&steps, "with_usage")?,
            ints(&steps, "cache_hits")?,
        );
        let mut out: Vec<Costs> = (0..steps.height())
            .map(|i| Costs {
                method: m[i].clone(),
                steps: s[i] as u64,
                calls: c[i] as u64,
                latency_median_s: med[i],
                latency_p95_s: p95[i],
                latency_max_s: max[i],
                latency_total_s: tot[i],
                tokens: tok[i] as u64,
                calls_with_usage: wu[i] as u64,
                cache_hits: ch[i] as u64,
            })
            .collect();
        out.sort_by(|a, b| a.method.cmp(&b.method));
        Ok(out)
    }

    /// Successful episodes by (method, number of steps taken), and episodes per method.
    pub fn steps_to_success(&self) -> Result<(StepsToSuccess, BTreeMap<String, u64>)> {
        let df = self.collect(
            self.episodes()?
                .filter(counted())
                .group_by([col("method"), col("steps"), col("success")])
                .agg([len().cast(DataType::Int64).alias("n")]),
        )?;
        let (m, s, ok, n) = (
            strs(&df, "method")?,
            ints(&df, "steps")?,
            bools(&df, "success")?,
            ints(&df, "n")?,
        );
        let mut by_step: BTreeMap<String, BTreeMap<i32, u64>> = BTreeMap::new();
        let mut totals: BTreeMap<String, u64> = BTreeMap::new();
        for i in 0..df.height() {
            *totals.entry(m[i].clone()).or_default() += n[i] as u64;
            if ok[i] {
                *by_step
                    .entry(m[i].clone())
                    .or_default()
                    .entry(s[i] as i32)
                    .or_default() += n[i] as u64;
            }
        }
        Ok((by_step, totals))
    }

    /// Episodes with a failure feedback, and how many still succeeded, by (method, level).
    pub fn recovery(&self) -> Result<Vec<RecoveryGroup>> {
        let df = self.collect(
            self.episodes()?
                .filter(col("first_failure_step").is_not_null().and(counted()))
                .group_by([col("method"), col("level")])
                .agg([
                    len().cast(DataType::Int64).alias("n"),
                    col("success").cast(DataType::Int64).sum().alias("k"),
                ]),
        )?;
        let (m, l, n, k) = (
            strs(&df, "method")?,
            ints(&df, "level")?,
            ints(&df, "n")?,
            ints(&df, "k")?,
        );
        let mut out: Vec<_> = (0..df.height())
            .map(|i| RecoveryGroup {
                method: m[i].clone(),
                level: l[i] as i32,
                n: n[i] as u64,
                k: k[i] as u64,
            })
            .collect();
        out.sort();
        Ok(out)
    }

    /// Grasp attempts and successful grasps by (target, method).
    pub fn grasps(&self) -> Result<Vec<GraspCount>> {
        let df = self.collect(
            self.steps()?
                .filter(col("action").eq(lit("grasp")).and(col("valid")))
                .group_by([col("target"), col("method")])
                .agg([
                    len().cast(DataType::Int64).alias("n"),
                    col("success").cast(DataType::Int64).sum().alias("k"),
                ]),
        )?;
        let (t, m, n, k) = (
            strs(&df, "target")?,
            strs(&df, "method")?,
            ints(&df, "n")?,
            ints(&df, "k")?,
        );
        let mut out: Vec<_> = (0..df.height())
            .map(|i| GraspCount {
                target: t[i].clone(),
                method: m[i].clone(),
                n: n[i] as u64,
                k: k[i] as u64,
            })
            .collect();
        out.sort();
        Ok(out)
    }
}

/// Per method, how many episodes succeeded after each number of planning steps.
pub type StepsToSuccess = BTreeMap<String, BTreeMap<i32, u64>>;

/// Failed episodes of one (method, level, root cause); sorted in that order.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct RootCauseGroup {
    pub method: String,
    pub level: i32,
    pub root_cause: String,
    pub n: u64,
}

/// Failed episodes of one (method, level, root cause, detail).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct RootCauseDetailGroup {
    pub method: String,
    pub level: i32,
    pub root_cause: String,
    pub detail: String,
    pub n: u64,
}

/// How often one method's steps carry one step-error label.
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct LabelCount {
    pub method: String,
    pub label: String,
    /// On steps that called the planner.
    pub with_call: u64,
    /// On all steps.
    pub all: u64,
}

/// Step-error labels by (run, episode id), then by step.
pub type StepLabels =
    std::collections::BTreeMap<(String, String), std::collections::BTreeMap<i32, Vec<String>>>;

/// Episodes of one (method, level) with a failure feedback (`n`), and how
/// many of them still succeeded (`k`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct RecoveryGroup {
    pub method: String,
    pub level: i32,
    pub n: u64,
    pub k: u64,
}

/// Grasp attempts (`n`) and successful grasps (`k`) of one (target, method).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord)]
pub struct GraspCount {
    pub target: String,
    pub method: String,
    pub n: u64,
    pub k: u64,
}

/// Episodes and successes of one (target, level, method) cell.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Cell {
    pub target: String,
    pub level: i32,
    pub method: String,
    pub n: u64,
    pub k: u64,
}

/// One episode's outcome, for pairing methods on scenes.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Outcome {
    pub method: String,
    pub level: i32,
    pub target: String,
    pub scene: String,
    pub run: String,
    pub episode_id: String,
    pub success: bool,
}

/// One counted episode, for the report's diagnosis tables.
#[derive(Debug, Clone, PartialEq)]
pub struct DiagEpisode {
    pub run: String,
    pub episode_id: String,
    pub method: String,
    pub planner: String,
    pub level: i32,
    pub target: String,
    pub success: bool,
    pub root_cause: Option<String>,
    pub root_cause_detail: Option<String>,
    pub planner_finding: Option<String>,
    pub steps: i32,
    pub clearing_actions: i32,
    /// The action of the first step (null: rejected).
    pub first_action: Option<String>,
}

/// One step in which an object left the workspace (taxonomy version 3).
#[derive(Debug, Clone, PartialEq)]
pub struct DiagKnockout {
    pub run: String,
    pub episode_id: String,
    pub method: String,
    pub level: i32,
    pub object: String,
    pub phase: String,
    pub mover: String,
    pub target_state: String,
}

/// What an episode page and the report's examples need of one episode.
#[derive(Debug, Clone, PartialEq)]
pub struct EpisodeRef {
    pub run: String,
    pub episode_id: String,
    /// The recording, as the export was given it.
    pub file: String,
    pub method: String,
    pub target: String,
    pub level: i32,
    pub scene: String,
    /// Null when no rule told (recorded at the MCP boundary without one).
    pub success: Option<bool>,
    pub root_cause: Option<String>,
    pub root_cause_detail: Option<String>,
    pub first_failure_step: Option<i32>,
    pub steps: i32,
}

/// Planner cost of one method.
#[derive(Debug, Clone, PartialEq)]
pub struct Costs {
    pub method: String,
    pub steps: u64,
    pub calls: u64,
    pub latency_median_s: Option<f64>,
    pub latency_p95_s: Option<f64>,
    pub latency_max_s: Option<f64>,
    pub latency_total_s: f64,
    pub tokens: u64,
    pub calls_with_usage: u64,
    pub cache_hits: u64,
}

/// A result column cast to `dtype`, in one chunk (so that `get` is O(1)).
fn column(df: &DataFrame, name: &str, dtype: DataType) -> Result<Column> {
    df.column(name)
        .and_then(|c| c.cast(&dtype))
        .map(|c| c.rechunk())
        .map_err(|e| wrong_type(name, e))
}

fn wrong_type(name: &str, e: PolarsError) -> AnalyzeError {
    AnalyzeError::Query {
        path: PathBuf::from(name),
        message: e.to_string(),
    }
}

fn strs(df: &DataFrame, name: &str) -> Result<Vec<String>> {
    let c = column(df, name, DataType::String)?;
    let ca = c.str().map_err(|e| wrong_type(name, e))?;
    Ok((0..ca.len())
        .map(|i| ca.get(i).unwrap_or("").to_string())
        .collect())
}

fn opt_strs(df: &DataFrame, name: &str) -> Result<Vec<Option<String>>> {
    let c = column(df, name, DataType::String)?;
    let ca = c.str().map_err(|e| wrong_type(name, e))?;
    Ok((0..ca.len())
        .map(|i| ca.get(i).map(str::to_string))
        .collect())
}

fn opt_ints(df: &DataFrame, name: &str) -> Result<Vec<Option<i64>>> {
    let c = column(df, name, DataType::Int64)?;
    let ca = c.i64().map_err(|e| wrong_type(name, e))?;
    Ok((0..ca.len()).map(|i| ca.get(i)).collect())
}

/// The `run`, `episode_id`, `step` and `labels` of exploded labels.
fn labels_of(steps: LazyFrame) -> LazyFrame {
    explode_labels(steps.select([
        col("run"),
        col("episode_id"),
        col("step").cast(DataType::Int64),
        col("labels"),
    ]))
}

/// A row per label of the rows with labels (only those are exploded), the
/// label in `labels`.
fn explode_labels(lf: LazyFrame) -> LazyFrame {
    lf.filter(col("labels").list().len().gt(lit(0)))
        .explode(
            cols(["labels"]),
            ExplodeOptions {
                empty_as_null: false,
                keep_nulls: false,
            },
        )
        .filter(col("labels").is_not_null())
}

/// The `run`, `episode_id`, `labels` and `step` columns of exploded labels.
fn label_rows(df: &DataFrame) -> Result<(StringChunked, StringChunked, StringChunked, Vec<i64>)> {
    let text = |name: &str| -> Result<StringChunked> {
        let c = column(df, name, DataType::String)?;
        c.str().cloned().map_err(|e| wrong_type(name, e))
    };
    Ok((
        text("run")?,
        text("episode_id")?,
        text("labels")?,
        ints(df, "step")?,
    ))
}

fn ints(df: &DataFrame, name: &str) -> Result<Vec<i64>> {
    let c = column(df, name, DataType::Int64)?;
    let ca = c.i64().map_err(|e| wrong_type(name, e))?;
    Ok((0..ca.len()).map(|i| ca.get(i).unwrap_or(0)).collect())
}

fn opt_bools(df: &DataFrame, name: &str) -> Result<Vec<Option<bool>>> {
    let c = column(df, name, DataType::Boolean)?;
    let ca = c.bool().map_err(|e| wrong_type(name, e))?;
    Ok((0..ca.len()).map(|i| ca.get(i)).collect())
}

fn bools(df: &DataFrame, name: &str) -> Result<Vec<bool>> {
    let c = column(df, name, DataType::Boolean)?;
    let ca = c.bool().map_err(|e| wrong_type(name, e))?;
    Ok((0..ca.len()).map(|i| ca.get(i).unwrap_or(false)).collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dataset::DatasetWriter;
    use crate::rows::{EpisodeRow, StepRow};
    use crate::taxonomy::TaxonomyConfig;
    use cleartrace_record::synth::Rng;

    fn synthetic(rng: &mut Rng, i: u64, steps: u32) -> (EpisodeRow, Vec<StepRow>) {
        loop {
            let (e, s) =
                crate::synth::episode(rng, 0, i, "full", "apple", 1, "apple-l1-00000", steps, 1.0);
            if s.len() >= 3 {
                return (e, s);
            }
        }
    }

    fn set(step: &mut StepRow, action: Option<&str>, valid: bool, success: bool) {
        step.action = action.map(str::to_string);
        step.valid = valid;
        step.success = success;
    }

    /// The diagnosis's first action of every episode: the action of its
    /// lowest step, wherever that row is stored, looking through an MCP
    /// `observe`, null for a rejected reply or an episode without steps,
    /// and each run's own where two runs hold the same episode id.
    #[test]
    fn the_first_action_is_each_episodes_lowest_step_in_its_own_run() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = Rng(7);
        let mut w = DatasetWriter::create(dir.path(), TaxonomyConfig::default()).unwrap();
        let mut expected = Vec::new();
        for run in ["a", "b"] {
            w.begin_run(run).unwrap();
            // An observe, then a push.
            let (e, mut s) = synthetic(&mut rng, 0, 4);
            set(&mut s[0], Some("observe"), true, true);
            set(
                &mut s[1],
                Some(if run == "a" { "push" } else { "pull" }),
                true,
                false,
            );
            expected.push((
                run,
                e.episode_id.clone(),
                Some(if run == "a" { "push" } else { "pull" }),
            ));
            w.push(e, s).unwrap();
            // A rejected reply first.
            let (e, mut s) = synthetic(&mut rng, 1, 4);
            set(&mut s[0], None, false, false);
            expected.push((run, e.episode_id.clone(), None));
            w.push(e, s).unwrap();
            // The lowest step stored last.
            let (e, mut s) = synthetic(&mut rng, 2, 4);
            set(&mut s[0], Some("lift"), true, true);
            s.reverse();
            expected.push((run, e.episode_id.clone(), Some("lift")));
            w.push(e, s).unwrap();
            // No steps at all.
            let (e, _) = synthetic(&mut rng, 3, 4);
            expected.push((run, e.episode_id.clone(), None));
            w.push(e, Vec::new()).unwrap();
        }
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let (episodes, _) = ds.diagnosis().unwrap();
        let got: Vec<(String, String, Option<String>)> = episodes
            .into_iter()
            .map(|e| (e.run, e.episode_id, e.first_action))
            .collect();
        let mut expected: Vec<(String, String, Option<String>)> = expected
            .into_iter()
            .map(|(r, e, a)| (r.to_string(), e, a.map(str::to_string)))
            .collect();
        expected.sort();
        assert_eq!(got, expected);
    }

    /// The planner costs are the exact statistics of the steps with a
    /// call, per method: a latency recorded on a step without a call does
    /// not count, a call without a latency counts as a call only.
    #[test]
    fn planner_costs_are_exact_over_the_steps_with_a_call() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = Rng(11);
        let mut w = DatasetWriter::create(dir.path(), TaxonomyConfig::default()).unwrap();
        w.begin_run("a").unwrap();
        // method to (steps, calls, latencies with a call, tokens, with usage, hits)
        type Expected = (u64, u64, Vec<f64>, u64, u64, u64);
        let mut expected: BTreeMap<String, Expected> = BTreeMap::new();
        for i in 0..60u64 {
            let method = ["full", "no-replan", "no-vlm"][(i % 3) as usize];
            let (mut e, mut steps) = synthetic(&mut rng, i, 6);
            e.method = method.into();
            let x = expected.entry(method.into()).or_default();
            for (k, s) in steps.iter_mut().enumerate() {
                s.method = method.into();
                let r = rng.next_u64();
                s.vlm_called = method != "no-vlm" && r % 4 != 0;
                s.latency_s = (r % 7 != 0).then(|| (r % 10_000) as f64 / 997.0);
                s.total_tokens = (r % 5 != 0).then_some((r % 900) as i64);
                s.cache = if r % 3 == 0 { "hit" } else { "miss" }.into();
                x.0 += 1;
                if s.vlm_called {
                    x.1 += 1;
                    x.2.extend(s.latency_s);
                }
                x.3 += s.total_tokens.unwrap_or(0) as u64;
                x.4 += u64::from(s.total_tokens.is_some());
                x.5 += u64::from(s.cache == "hit");
                s.step = k as i32;
            }
            w.push(e, steps).unwrap();
        }
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let got = ds.planner_costs().unwrap();
        assert_eq!(got.len(), 3);
        for c in got {
            let (steps, calls, mut lat, tokens, with_usage, hits) = expected[&c.method].clone();
            assert_eq!(
                (c.steps, c.calls, c.tokens, c.calls_with_usage, c.cache_hits),
                (steps, calls, tokens, with_usage, hits),
                "{}",
                c.method
            );
            lat.sort_by(f64::total_cmp);
            // Linear interpolation between the order statistics around
            // (n - 1) q.
            let q = |q: f64| {
                (!lat.is_empty()).then(|| {
                    let h = (lat.len() - 1) as f64 * q;
                    let (lo, hi) = (h.floor() as usize, h.ceil() as usize);
                    lat[lo] + (h - lo as f64) * (lat[hi] - lat[lo])
                })
            };
            let close = |a: Option<f64>, b: Option<f64>| match (a, b) {
                (Some(a), Some(b)) => (a - b).abs() <= 1e-12 * b.abs().max(1.0),
                (a, b) => a == b,
            };
            assert!(
                close(c.latency_median_s, q(0.5)),
                "{}: median {:?}",
                c.method,
                c.latency_median_s
            );
            assert!(
                close(c.latency_p95_s, q(0.95)),
                "{}: p95 {:?}",
                c.method,
                c.latency_p95_s
            );
            assert_eq!(c.latency_max_s, lat.last().copied(), "{}", c.method);
            assert!(
                close(Some(c.latency_total_s), Some(lat.iter().sum())),
                "{}",
                c.method
            );
        }
    }

    /// The failure examples' candidates are each episode's lowest step with
    /// each label, and the labels of a few episodes are exactly theirs in
    /// the table of every episode's, also where two runs share an id.
    #[test]
    fn the_labels_of_some_episodes_agree_with_the_labels_of_all() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = Rng(3);
        let mut w = DatasetWriter::create(dir.path(), TaxonomyConfig::default()).unwrap();
        let names = ["collision", "no_progress", "invalid_args"];
        for run in ["a", "b"] {
            w.begin_run(run).unwrap();
            for i in 0..12u64 {
                let (e, mut steps) = synthetic(&mut rng, i, 6);
                for s in &mut steps {
                    let r = rng.next_u64();
                    s.labels = names
                        .iter()
                        .enumerate()
                        .filter(|(k, _)| r >> k & 1 == 1)
                        .map(|(_, n)| n.to_string())
                        .collect();
                }
                // The lowest labelled step stored last.
                steps.reverse();
                w.push(e, steps).unwrap();
            }
        }
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let all = ds.labelled_steps(None).unwrap();
        assert!(all.len() > 10, "{} episodes with labels", all.len());

        // Each label's candidates: the lowest step of every episode with it.
        let keys: Vec<(String, String)> = all.keys().cloned().collect();
        let index = |run: &str, id: &str| keys.iter().position(|k| k.0 == run && k.1 == id);
        let mut got = ds.label_first_steps(index).unwrap();
        let mut expected: BTreeMap<String, Vec<(usize, i32)>> = BTreeMap::new();
        for (i, steps) in all.values().enumerate() {
            for name in names {
                if let Some((&step, _)) = steps.iter().find(|(_, l)| l.iter().any(|l| l == name)) {
                    expected
                        .entry(name.to_string())
                        .or_default()
                        .push((i, step));
                }
            }
        }
        for v in got.values_mut() {
            v.sort();
        }
        assert_eq!(got, expected);
        // An episode the caller does not number is left out.
        let none = ds.label_first_steps(|_, _| None).unwrap();
        assert!(none.is_empty());

        // A few episodes: theirs alone, each run's own.
        let some: Vec<(&str, &str)> = keys
            .iter()
            .step_by(3)
            .map(|(r, e)| (r.as_str(), e.as_str()))
            .collect();
        assert!(some.iter().any(|k| k.0 == "a") && some.iter().any(|k| k.0 == "b"));
        let got = ds.labelled_steps(Some(&some)).unwrap();
        let expected: StepLabels = all
            .iter()
            .filter(|(k, _)| some.contains(&(k.0.as_str(), k.1.as_str())))
            .map(|(k, v)| (k.clone(), v.clone()))
            .collect();
        assert_eq!(got, expected);
        assert!(ds.labelled_steps(Some(&[])).unwrap().is_empty());
    }

    /// The report's scene count is of the counted episodes' scenes: an
    /// infrastructure error's or an unknown outcome's scene alone is not
    /// counted, a scene run by several methods or runs is counted once.
    #[test]
    fn the_counted_scenes_are_the_outcomes_scenes() {
        let dir = tempfile::tempdir().unwrap();
        let mut rng = Rng(5);
        let mut w = DatasetWriter::create(dir.path(), TaxonomyConfig::default()).unwrap();
        for run in ["a", "b"] {
            w.begin_run(run).unwrap();
            for i in 0..8u64 {
                let (mut e, s) = synthetic(&mut rng, i, 3);
                e.scene = format!("scene-{}", i % 3);
                e.success = Some(i % 2 == 0);
                w.push(e, s).unwrap();
            }
            let (mut e, s) = synthetic(&mut rng, 8, 3);
            e.scene = "infrastructure-only".into();
            e.root_cause = Some("infrastructure_error".into());
            e.success = Some(false);
            w.push(e, s).unwrap();
            let (mut e, s) = synthetic(&mut rng, 9, 3);
            e.scene = "unknown-only".into();
            e.success = None;
            w.push(e, s).unwrap();
        }
        w.finish().unwrap();
        let ds = Dataset::open(dir.path()).unwrap();
        let scenes: std::collections::BTreeSet<String> = ds
            .outcomes()
            .unwrap()
            .into_iter()
            .map(|o| o.scene)
            .collect();
        assert_eq!(scenes.len(), 3);
        assert_eq!(ds.counted_scenes().unwrap(), scenes.len());
    }
}
