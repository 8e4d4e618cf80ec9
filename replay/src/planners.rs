//! Which planner answers an episode, as data: [`PlannerSpec`] names a
//! built-in planner, a script or a VLM endpoint, with the reply cache and
//! fault injection around it, and [`PlannerSpec::build`] makes it. `record`,
//! `bench`, `replay --replan` and the Python package all build planners
//! here, so the same flags mean the same planner everywhere.

use std::path::{Path, PathBuf};
use std::time::Duration;

use crate::heuristic::Heuristic;
use crate::lookahead::{Lookahead, LookaheadParams};
use crate::source::{Cache, FaultInjection, MissPolicy, Planner, Scripted};
use crate::vlm_planner::{VlmClient, VlmConfig};

/// Largest `--script` file read, in bytes.
pub const SCRIPT_MAX_BYTES: u64 = 16 << 20;
/// Largest reply-cache entry read, in bytes.
pub const CACHE_ENTRY_MAX_BYTES: u64 = 16 << 20;

/// The planner that answers each step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlannerChoice {
    /// The offline geometric planner.
    Heuristic,
    /// Simulates every candidate action in a model of the observed scene.
    Lookahead,
    /// An OpenAI-compatible endpoint.
    Vlm,
    /// A fixed list of replies.
    Scripted,
}

impl PlannerChoice {
    /// The name a run's manifest gives it.
    pub fn as_str(self) -> &'static str {
        match self {
            PlannerChoice::Heuristic => "heuristic",
            PlannerChoice::Lookahead => "lookahead",
            PlannerChoice::Vlm => "vlm",
            PlannerChoice::Scripted => "scripted",
        }
    }
}

/// Everything that decides which planner a run uses.
#[derive(Debug, Clone)]
pub struct PlannerSpec {
    pub choice: PlannerChoice,
    /// Base URL of the endpoint, for [`PlannerChoice::Vlm`].
    pub vlm_url: Option<String>,
    /// Model name, for [`PlannerChoice::Vlm`].
    pub model: Option<String>,
    /// Environment variable holding the API key (never recorded).
    pub api_key_env: String,
    pub json_mode: bool,
    pub stream: bool,
    /// Extra trusted certificates (PEM) for an `https://` endpoint.
    pub ca_cert: Option<PathBuf>,
    /// Seconds allowed for one VLM request, body included.
    pub vlm_timeout_s: f64,
    /// The knock-out bound the lookahead's model judges by (metres).
    pub knockout_bound_m: f32,
    /// 1 or 2, for [`PlannerChoice::Lookahead`].
    pub lookahead_depth: u8,
    /// One reply per line, for [`PlannerChoice::Scripted`].
    pub script: Option<PathBuf>,
    /// A reply cache directory around the planner.
    pub cache: Option<PathBuf>,
    pub miss_policy: MissPolicy,
    /// Corrupt this fraction of replies (0 = off).
    pub fault_rate: f64,
    pub fault_seed: u64,
}

impl PlannerSpec {
    /// `choice` with every other setting at the command line's default.
    pub fn new(choice: PlannerChoice) -> PlannerSpec {
        PlannerSpec {
            choice,
            vlm_url: None,
            model: None,
            api_key_env: "OPENAI_API_KEY".into(),
            json_mode: false,
            stream: false,
            ca_cert: None,
            vlm_timeout_s: 120.0,
            knockout_bound_m: 0.25,
            lookahead_depth: 2,
            script: None,
            cache: None,
            miss_policy: MissPolicy::Live,
            fault_rate: 0.0,
            fault_seed: 1,
        }
    }

    /// Makes the planner: reads the script, checks the cache directory,
    /// connects nothing yet (the first request does).
    pub fn build(&self) -> Result<Box<dyn Planner>, PlannerError> {
        if !(0.0..=1.0).contains(&self.fault_rate) {
            return Err(PlannerError::FaultRate(self.fault_rate));
        }
        let base: Box<dyn Planner> = match self.choice {
            PlannerChoice::Heuristic => Box::new(Heuristic::new()),
            PlannerChoice::Lookahead => {
                let mut l = Lookahead::with_params(LookaheadParams {
                    depth: self.lookahead_depth,
                    ..LookaheadParams::default()
                });
                // The model judges knock-outs as the episode does.
                l.sim.table_region_half_m = self.knockout_bound_m;
                Box::new(l)
            }
            PlannerChoice::Scripted => {
                let path = self.script.as_ref().ok_or(PlannerError::Missing {
                    planner: "scripted",
                    option: "--script FILE",
                })?;
                Box::new(Scripted::from_file(path)?)
            }
            PlannerChoice::Vlm => {
                let missing = |option| PlannerError::Missing {
                    planner: "vlm",
                    option,
                };
                let url = self.vlm_url.as_deref().ok_or(missing("--vlm-url URL"))?;
                let model = self.model.as_deref().ok_or(missing("--model NAME"))?;
                let mut c = VlmConfig::new(url, model);
                c.api_key_env = self.api_key_env.clone();
                c.json_mode = self.json_mode;
                c.stream = self.stream;
                c.ca_cert = self.ca_cert.clone();
                let t = self.vlm_timeout_s;
                if !(t.is_finite() && t > 0.0 && t <= 86_400.0) {
                    return Err(PlannerError::Timeout(t));
                }
                c.timeout = Duration::from_secs_f64(t);
                Box::new(VlmClient::new(c).map_err(PlannerError::Client)?)
            }
        };
        let base: Box<dyn Planner> = match &self.cache {
            Some(dir) => {
                check_cache_dir(dir)?;
                let request = base.request();
                Box::new(Cache::new(self.miss_policy, Some(base), request).with_dir(dir)?)
            }
            None => base,
        };
        Ok(if self.fault_rate > 0.0 {
            Box::new(FaultInjection::new(base, self.fault_rate, self.fault_seed))
        } else {
            base
        })
    }
}

/// Why a planner could not be made. Every variant names the option or the
/// file at fault.
#[derive(Debug, thiserror::Error)]
pub enum PlannerError {
    #[error("--planner {planner} needs {option}")]
    Missing {
        planner: &'static str,
        option: &'static str,
    },
    #[error("--vlm-timeout must be between 0 and 86400 seconds, not {0}")]
    Timeout(f64),
    #[error("--fault-rate {0} is not in [0, 1]")]
    FaultRate(f64),
    #[error(transparent)]
    Client(cleartrace_vlm::VlmError),
    #[error(transparent)]
    Script(#[from] crate::source::ScriptError),
    #[error(transparent)]
    Cache(#[from] crate::source::CacheError),
}

/// A cache is a directory of small JSON files; say so before the cache reads it.
fn check_cache_dir(dir: &Path) -> Result<(), crate::source::CacheError> {
    use crate::source::CacheError;
    match std::fs::metadata(dir) {
        Ok(m) if !m.is_dir() => Err(CacheError::NotADirectory(dir.to_path_buf())),
        Ok(_) => {
            let entries = std::fs::read_dir(dir).map_err(|e| CacheError::Io {
                path: dir.to_path_buf(),
                source: e,
            })?;
            for e in entries.flatten() {
                let p = e.path();
                let len = e.metadata().map(|m| m.len()).unwrap_or(0);
                if p.extension().is_some_and(|x| x == "json") && len > CACHE_ENTRY_MAX_BYTES {
                    return Err(CacheError::EntryTooLarge { path: p, len });
                }
            }
            Ok(())
        }
        Err(_) => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_planner_missing_its_option_says_which() {
        let e = PlannerSpec::new(PlannerChoice::Vlm).build().err().unwrap();
        assert_eq!(e.to_string(), "--planner vlm needs --vlm-url URL");
        let e = PlannerSpec::new(PlannerChoice::Scripted)
            .build()
            .err()
            .unwrap();
        assert_eq!(e.to_string(), "--planner scripted needs --script FILE");
        let mut s = PlannerSpec::new(PlannerChoice::Vlm);
        s.vlm_url = Some("http://127.0.0.1:1".into());
        s.model = Some("m".into());
        s.vlm_timeout_s = 0.0;
        assert!(matches!(s.build(), Err(PlannerError::Timeout(_))));
        s.vlm_timeout_s = 5.0;
        assert!(s.build().is_ok());
    }

    #[test]
    fn a_script_file_is_read_bounded_and_must_not_be_empty() {
        let dir = tempfile::tempdir().unwrap();
        let f = dir.path().join("s.jsonl");
        std::fs::write(&f, "\n  \n").unwrap();
        let mut s = PlannerSpec::new(PlannerChoice::Scripted);
        s.script = Some(f.clone());
        let e = s.build().err().unwrap().to_string();
        assert!(e.contains("s.jsonl") && e.contains("empty"), "{e}");
        std::fs::write(&f, "\"grasp()\"\ngrasp()\n").unwrap();
        assert!(s.build().is_ok());
        let file = dir.path().join("cache");
        std::fs::write(&file, "x").unwrap();
        let mut s = PlannerSpec::new(PlannerChoice::Heuristic);
        s.cache = Some(file);
        let e = s.build().err().unwrap().to_string();
        assert!(e.contains("--cache is a file"), "{e}");
    }
}
