//! The statistics behind every comparison in a report: Wilson intervals on
//! rates, the exact McNemar test for methods run on the same scenes, Fisher's
//! exact test when the scenes differ, and Holm's correction across a family
//! of comparisons.
//!
//! All tests are two-sided and exact (no normal approximations), computed in
//! log space so that they stay accurate for corpora of 100k episodes.

pub use cleartrace_schemas::wilson;
use serde::Serialize;

/// A rate with its Wilson 95% interval.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Rate {
    pub k: u64,
    pub n: u64,
    pub rate: Option<f64>,
    pub lo: f64,
    pub hi: f64,
}

impl Rate {
    pub fn new(k: u64, n: u64) -> Rate {
        let (lo, hi) = wilson_u64(k, n);
        Rate {
            k,
            n,
            rate: (n > 0).then(|| k as f64 / n as f64),
            lo,
            hi,
        }
    }

    /// `7/10 0.70 [0.40, 0.89]`, or `0/0 -` for an empty cell.
    pub fn cell(&self) -> String {
        match self.rate {
            Some(r) => format!(
                "{}/{} {:.2} [{:.2}, {:.2}]",
                self.k, self.n, r, self.lo, self.hi
            ),
            None => "0/0 -".to_string(),
        }
    }
}

fn wilson_u64(k: u64, n: u64) -> (f64, f64) {
    match (u32::try_from(k), u32::try_from(n)) {
        (Ok(k), Ok(n)) => wilson(k, n),
        // Beyond 4e9 trials the interval is the point: scale down exactly.
        _ => {
            let s = n.div_ceil(u64::from(u32::MAX));
            wilson((k / s) as u32, (n / s) as u32)
        }
    }
}

/// ln(k!) for k in 0..=n, built once per test.
struct LnFactorial(Vec<f64>);

impl LnFactorial {
    fn new(n: u64) -> LnFactorial {
        let mut v = Vec::with_capacity(n as usize + 1);
        v.push(0.0);
        let mut acc = 0.0f64;
        for k in 1..=n {
            acc += (k as f64).ln();
            v.push(acc);
        }
        LnFactorial(v)
    }
    fn get(&self, k: u64) -> f64 {
        self.0[k as usize]
    }
    fn ln_choose(&self, n: u64, k: u64) -> f64 {
        self.get(n) - self.get(k) - self.get(n - k)
    }
}

/// ln(sum(exp(x))) without overflow.
fn log_sum_exp(xs: impl Iterator<Item = f64>) -> f64 {
    let xs: Vec<f64> = xs.collect();
    let m = xs.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    if m == f64::NEG_INFINITY {
        return m;
    }
    m + xs.iter().map(|x| (x - m).exp()).sum::<f64>().ln()
}

/// The exact McNemar test on paired outcomes.
///
/// `b` pairs where only the first method succeeded, `c` where only the second
/// did. Under the null hypothesis each discordant pair is a fair coin, so the
/// two-sided p-value is `min(1, 2 P(X <= min(b, c)))` with `X ~ Bin(b + c, 1/2)`.
/// No discordant pairs give p = 1.
pub fn mcnemar_exact(b: u64, c: u64) -> f64 {
    let n = b + c;
    if n == 0 {
        return 1.0;
    }
    let lf = LnFactorial::new(n);
    let half = -(n as f64) * std::f64::consts::LN_2;
    let tail = log_sum_exp((0..=b.min(c)).map(|i| lf.ln_choose(n, i) + half));
    (2.0 * tail.exp()).min(1.0)
}

/// Fisher's exact test, two-sided, on the 2x2 table
/// `[[a, b], [c, d]]` (rows: the two methods; columns: success, failure).
///
/// The p-value sums the hypergeometric probabilities of every table with the
/// observed margins that is no more likely than the observed one (R's
/// `fisher.test` convention, with the same relative tolerance of 1e-7).
pub fn fisher_exact(a: u64, b: u64, c: u64, d: u64) -> f64 {
    let n = a + b + c + d;
    if n == 0 {
        return 1.0;
    }
    let (r1, c1) = (a + b, a + c);
    let lf = LnFactorial::new(n);
    let ln_p = |x: u64| -> f64 {
        // Table with top-left x: [[x, r1-x], [c1-x, n-r1-c1+x]].
        lf.ln_choose(c1, x) + lf.ln_choose(n - c1, r1 - x) - lf.ln_choose(n, r1)
    };
    let lo = (r1 + c1).saturating_sub(n);
    let hi = r1.min(c1);
    let observed = ln_p(a);
    let cutoff = observed + (1.0 + 1e-7f64).ln();
    let p = log_sum_exp((lo..=hi).map(ln_p).filter(|&lp| lp <= cutoff)).exp();
    p.min(1.0)
}

/// Holm's step-down adjustment of a family of p-values, in their original
/// order. Controls the family-wise error rate without assuming independence.
pub fn holm(p: &[f64]) -> Vec<f64> {
    let m = p.len();
    let mut order: Vec<usize> = (0..m).collect();
    order.sort_by(|&i, &j| p[i].total_cmp(&p[j]).then(i.cmp(&j)));
    let mut adjusted = vec![0.0; m];
    let mut running = 0.0f64;
    for (rank, &i) in order.iter().enumerate() {
        let v = ((m - rank) as f64 * p[i]).min(1.0);
        running = running.max(v);
        adjusted[i] = running;
    }
    adjusted
}

/// Which test compared two methods.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum TestKind {
    /// Paired on identical scenes.
    #[serde(rename = "mcnemar")]
    McNemar,
    /// Unpaired: the scene sets differ.
    Fisher,
}

/// One method compared with a baseline.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Comparison {
    pub test: TestKind,
    pub baseline: Rate,
    pub candidate: Rate,
    /// Pairs where only the baseline succeeded (McNemar only).
    pub baseline_only: Option<u64>,
    /// Pairs where only the candidate succeeded (McNemar only).
    pub candidate_only: Option<u64>,
    /// Episodes without a counterpart on the other side, left out of a paired test.
    pub unpaired: u64,
    pub p_value: f64,
    /// Holm-adjusted across the family the comparison was part of.
    pub p_adjusted: f64,
}

impl Comparison {
    /// Candidate rate minus baseline rate.
    pub fn delta(&self) -> Option<f64> {
        Some(self.candidate.rate? - self.baseline.rate?)
    }

    /// Compares paired outcomes (the same scenes, in the same order).
    pub fn paired(pairs: &[(bool, bool)]) -> Comparison {
        let n = pairs.len() as u64;
        let kb = pairs.iter().filter(|p| p.0).count() as u64;
        let kc = pairs.iter().filter(|p| p.1).count() as u64;
        let b = pairs.iter().filter(|p| p.0 && !p.1).count() as u64;
        let c = pairs.iter().filter(|p| !p.0 && p.1).count() as u64;
        let p = mcnemar_exact(b, c);
        Comparison {
            test: TestKind::McNemar,
            baseline: Rate::new(kb, n),
            candidate: Rate::new(kc, n),
            baseline_only: Some(b),
            candidate_only: Some(c),
            unpaired: 0,
            p_value: p,
            p_adjusted: p,
        }
    }

    /// Compares independent samples.
    pub fn unpaired(baseline: Rate, candidate: Rate) -> Comparison {
        let p = fisher_exact(
            baseline.k,
            baseline.n - baseline.k,
            candidate.k,
            candidate.n - candidate.k,
        );
        Comparison {
            test: TestKind::Fisher,
            baseline,
            candidate,
            baseline_only: None,
            candidate_only: None,
            unpaired: 0,
            p_value: p,
            p_adjusted: p,
        }
    }
}

/// Applies Holm's correction to a family of comparisons in place.
pub fn adjust_family(family: &mut [&mut Comparison]) {
    let p: Vec<f64> = family.iter().map(|c| c.p_value).collect();
    for (c, adj) in family.iter_mut().zip(holm(&p)) {
        c.p_adjusted = adj;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn close(a: f64, b: f64, tol: f64) -> bool {
        (a - b).abs() <= tol
    }

    #[test]
    fn wilson_seven_of_ten() {
        let r = Rate::new(7, 10);
        assert!(
            close(r.lo, 0.397, 5e-4) && close(r.hi, 0.892, 5e-4),
            "{r:?}"
        );
        assert_eq!(r.cell(), "7/10 0.70 [0.40, 0.89]");
        assert_eq!(Rate::new(0, 0).cell(), "0/0 -");
    }

    #[test]
    fn mcnemar_matches_the_binomial_tail() {
        // 2 * (C(10,0) + C(10,1)) / 2^10
        assert!(close(mcnemar_exact(1, 9), 22.0 / 1024.0, 1e-12));
        assert!(close(mcnemar_exact(9, 1), 22.0 / 1024.0, 1e-12));
        // Symmetric tables are not evidence of anything.
        assert_eq!(mcnemar_exact(5, 5), 1.0);
        assert_eq!(mcnemar_exact(0, 0), 1.0);
        // 2 * P(X <= 0), X ~ Bin(6, 1/2) = 2/64.
        assert!(close(mcnemar_exact(0, 6), 2.0 / 64.0, 1e-12));
        // Large counts stay finite and tiny.
        let p = mcnemar_exact(4000, 5000);
        assert!(p > 0.0 && p < 1e-20, "{p}");
    }

    #[test]
    fn fisher_matches_known_values() {
        // Fisher's tea-tasting experiment: p = 34/70.
        assert!(close(fisher_exact(3, 1, 1, 3), 34.0 / 70.0, 1e-9));
        // R: fisher.test(matrix(c(1, 11, 9, 3), 2)) gives p = 0.002759.
        assert!(close(fisher_exact(1, 9, 11, 3), 0.002_759_456, 1e-8));
        assert_eq!(fisher_exact(5, 5, 5, 5), 1.0);
        assert_eq!(fisher_exact(0, 0, 0, 0), 1.0);
    }

    #[test]
    fn holm_steps_down_and_stays_monotone() {
        let adj = holm(&[0.01, 0.04, 0.03, 0.005]);
        // Sorted: 0.005*4 = 0.02, 0.01*3 = 0.03, 0.03*2 = 0.06, 0.04*1 -> max(0.06, 0.04).
        let want = [0.03, 0.06, 0.06, 0.02];
        for (a, w) in adj.iter().zip(want) {
            assert!(close(*a, w, 1e-12), "{adj:?}");
        }
        assert!(holm(&[]).is_empty());
        assert_eq!(holm(&[0.9, 0.8]), vec![1.0, 1.0]);
    }

    #[test]
    fn comparisons_count_discordant_pairs() {
        let pairs = [
            (true, true),
            (true, false),
            (false, true),
            (false, true),
            (false, false),
        ];
        let c = Comparison::paired(&pairs);
        assert_eq!((c.baseline_only, c.candidate_only), (Some(1), Some(2)));
        assert_eq!((c.baseline.k, c.candidate.k, c.candidate.n), (2, 3, 5));
        assert!(close(c.delta().unwrap(), 0.2, 1e-12));
        assert_eq!(c.p_value, 1.0);
    }
}
