//! `coin report DIR`: the tables (`DIR/report.md`) and plots (`DIR/plots/*.png`) of the
//! paper's figures, made from the completion rates the experiments wrote into `DIR`.

use std::path::Path;

use anyhow::Context;
use coin_env::Combination;
use plotters::prelude::*;

use crate::UsageError;
use crate::holdout::{Results, RunResult};
use crate::new_observation::{NewObservationResults, SpaceResult};
use crate::plot::{self, FONT_FAMILY};

/// Which combinations a table column takes.
type Picks<'a> = dyn Fn(&Combination) -> bool + 'a;

/// Mean and standard deviation (over combinations and seeds, as the paper's error bars) of
/// `n` completion rates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Stat {
    pub mean: f64,
    pub std: f64,
    pub n: usize,
}

impl Stat {
    pub fn of(values: &[f64]) -> Option<Stat> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n as f64;
        Some(Stat { mean, std: var.sqrt(), n })
    }
}

/// One of the paper's figures: a value per category and series, a table and a bar chart.
pub struct Figure {
    pub file: &'static str,
    pub title: String,
    pub category: &'static str,
    pub categories: Vec<String>,
    /// A name, a color and a value per category.
    pub series: Vec<(String, RGBColor, Vec<Option<Stat>>)>,
}

const SEEN: RGBColor = RGBColor(76, 175, 80);
const UNSEEN: RGBColor = RGBColor(33, 150, 243);
const SINGLE: RGBColor = RGBColor(229, 57, 53);
const PAPER: RGBColor = RGBColor(158, 158, 158);
const FINETUNE: RGBColor = RGBColor(255, 152, 0);

/// Rates of the runs of `experiment`/`group`, on the combinations `pick` keeps (given the
/// run's training set).
fn rates(r: &Results, group: &str, pick: &dyn Fn(&RunResult, &Combination) -> bool) -> Vec<f64> {
    (r.runs.values().filter(|run| run.group == group))
        .flat_map(|run| run.completion.iter().filter_map(move |(c, v)| c.parse().ok().filter(|c| pick(run, c)).map(|_| *v)))
        .collect()
}

fn seen(run: &RunResult, c: &Combination) -> bool {
    run.trained_on.contains(&c.to_string())
}

/// Rates of the single-combination agents on the `(seed, combination)` pairs `want`, each
/// from the agent of that seed, if every pair has one (an average over some would compare
/// other combinations).
fn single(r: &Results, want: &[(u64, Combination)]) -> Option<Stat> {
    let rate = |(seed, c): &(u64, Combination)| {
        let key = c.to_string();
        r.runs.values().filter(|run| run.experiment == "individual" && run.seed == *seed).find_map(|run| run.completion.get(&key).copied())
    };
    let rates: Option<Vec<f64>> = want.iter().map(rate).collect();
    Stat::of(&rates?)
}

/// The `(seed, combination)` pairs the runs of `group` held out: each seed's draw its own.
fn held_out_by(r: &Results, group: &str) -> Vec<(u64, Combination)> {
    let mut out: Vec<(u64, Combination)> = (r.runs.values().filter(|run| run.group == group))
        .flat_map(|run| run.completion.keys().filter(|c| !run.trained_on.contains(c)).filter_map(|c| c.parse().ok().map(|c| (run.seed, c))))
        .collect();
    out.sort();
    out.dedup();
    out
}

fn figures(r: &Results) -> Vec<Figure> {
    let mut out = Vec::new();
    let has = |group: &str| r.runs.values().any(|run| run.group == group);
    let s = &r.scale;

    let groups: Vec<u32> = s.holdouts.iter().copied().filter(|p| has(&format!("random-{p}"))).collect();
    if !groups.is_empty() {
        let col = |f: &dyn Fn(&str) -> Option<Stat>| groups.iter().map(|p| f(&format!("random-{p}"))).collect::<Vec<_>>();
        out.push(Figure {
            file: "fig3_random_holdout.png",
            title: "Completion at random hold-outs (Fig. 3)".into(),
            category: "held out",
            categories: groups.iter().map(|p| format!("{p} %")).collect(),
            series: vec![
                ("seen".into(), SEEN, col(&|g| Stat::of(&rates(r, g, &seen)))),
                ("unseen".into(), UNSEEN, col(&|g| Stat::of(&rates(r, g, &|run, c| !seen(run, c))))),
                ("single-combination agents, on the unseen".into(), SINGLE, col(&|g| single(r, &held_out_by(r, g)))),
            ],
        });
    }

    if has("random-25") {
        // Space names are unique across the three kinds, so a name alone picks its combinations.
        let categories: Vec<String> = (s.observations.iter().map(|o| o.name()))
            .chain(s.actions.iter().map(|a| a.name()))
            .chain(s.instructions.iter().map(|i| i.name()))
            .map(str::to_string)
            .collect();
        let contains = |c: &Combination, space: &str| [c.obs.name(), c.action.name(), c.instruction.name()].contains(&space);
        let col = |f: &dyn Fn(&Picks<'_>) -> Option<Stat>| categories.iter().map(|k| f(&|c| contains(c, k))).collect::<Vec<_>>();
        out.push(Figure {
            file: "fig5_by_space.png",
            title: "Completion by space, 25 % held out (Fig. 5)".into(),
            category: "space",
            categories: categories.clone(),
            series: vec![
                ("seen".into(), SEEN, col(&|p| Stat::of(&rates(r, "random-25", &|run, c| seen(run, c) && p(c))))),
                ("unseen".into(), UNSEEN, col(&|p| Stat::of(&rates(r, "random-25", &|run, c| !seen(run, c) && p(c))))),
                (
                    "single-combination agents, on the unseen".into(),
                    SINGLE,
                    col(&|p| single(r, &held_out_by(r, "random-25").into_iter().filter(|(_, c)| p(c)).collect::<Vec<_>>())),
                ),
            ],
        });
    }

    let budget: Vec<(u32, usize)> = s.budget.iter().copied().filter(|(p, _)| has(&format!("budget-{p}"))).collect();
    if !budget.is_empty() {
        let col = |f: &dyn Fn(&str) -> Option<Stat>| budget.iter().map(|(p, _)| f(&format!("budget-{p}"))).collect::<Vec<_>>();
        out.push(Figure {
            file: "fig4_fixed_budget.png",
            title: "Completion with a fixed number of training episodes (Fig. 4)".into(),
            category: "trained on × episodes",
            categories: budget.iter().map(|(p, e)| format!("{p} % × {e}")).collect(),
            series: vec![
                ("seen".into(), SEEN, col(&|g| Stat::of(&rates(r, g, &seen)))),
                ("unseen".into(), UNSEEN, col(&|g| Stat::of(&rates(r, g, &|run, c| !seen(run, c))))),
            ],
        });
    }

    let levels: Vec<u32> = s.hard_levels.iter().copied().filter(|l| has(&format!("hard-{l}"))).collect();
    if !levels.is_empty() {
        let hard = s.hard();
        let is_hard = |c: &Combination| hard.contains(c);
        let n = s.combos().len();
        let mut categories = vec!["single-combination agents".to_string(), "random 25 % hold-out".into()];
        // Each seed's single-combination agents, for the seeds the hard hold-outs ran.
        let mut seeds: Vec<u64> = r.runs.values().filter(|run| run.experiment == "hard-holdout").map(|run| run.seed).collect();
        seeds.sort();
        seeds.dedup();
        let hard_pairs: Vec<(u64, Combination)> = seeds.iter().flat_map(|&seed| hard.iter().map(move |&c| (seed, c))).collect();
        let mut ours = vec![single(r, &hard_pairs), Stat::of(&rates(r, "random-25", &|run, c| is_hard(c) && !seen(run, c)))];
        // The paper's Fig. 6 (full grid, DistilGPT-2), as the issue quotes it.
        let paper_of = |l: u32| match l {
            8 => Some((0.26, 0.08)),
            32 => Some((0.21, 0.12)),
            55 => Some((0.20, 0.10)),
            _ => None,
        };
        let mut paper = vec![Some((0.35, 0.18)), Some((0.34, 0.07))];
        for &l in &levels {
            let run = r.runs.values().find(|run| run.group == format!("hard-{l}")).expect("has() found it");
            let held = 100.0 * (n - run.trained_on.len()) as f64 / n as f64;
            categories.push(format!("hard, {l} % ({held:.0} % here)"));
            ours.push(Stat::of(&rates(r, &format!("hard-{l}"), &|_, c| is_hard(c))));
            paper.push(paper_of(l));
        }
        let paper = paper.into_iter().map(|p| p.map(|(mean, std)| Stat { mean, std, n: 0 })).collect();
        out.push(Figure {
            file: "fig6_hard.png",
            title: format!("Zero-shot completion on the {} hard combinations (Fig. 6)", hard.len()),
            category: "agent",
            categories,
            series: vec![("ours".into(), UNSEEN, ours), ("paper".into(), PAPER, paper)],
        });
    }
    out
}

fn new_observation_figure(r: &NewObservationResults) -> Figure {
    // In the world's order of spaces, not the alphabet's.
    let spaces: Vec<(&String, &SpaceResult)> = coin_env::ObservationSpace::ALL.iter().filter_map(|o| r.spaces.get_key_value(o.name())).collect();
    let categories: Vec<String> = spaces.iter().map(|(k, _)| k.to_string()).collect();
    let col = |f: &dyn Fn(&SpaceResult) -> Option<f64>| spaces.iter().map(|(_, s)| f(s).map(|v| Stat { mean: v, std: 0.0, n: 1 })).collect::<Vec<_>>();
    let mut series = Vec::new();
    for (k, (name, label)) in [("all", "live, all episodes"), ("half", "live, half"), ("quarter", "live, quarter")].into_iter().enumerate() {
        series.push((label.to_string(), [SEEN, UNSEEN, RGBColor(144, 202, 249)][k], col(&|s| s.live.get(name).copied())));
    }
    series.push(("scratch".into(), SINGLE, col(&|s| s.scratch)));
    series.push(("fine-tune all".into(), FINETUNE, col(&|s| s.finetune)));
    Figure {
        file: "fig7_new_observation.png",
        title: "A new observation space, on its combinations (Fig. 7)".into(),
        category: "new space",
        categories,
        series,
    }
}

/// A figure as a markdown table: `mean ± std` of completion (0–1), and how many rates.
pub fn markdown(f: &Figure) -> String {
    let mut out = format!("**{}**\n\n| {} |", f.title, f.category);
    for (name, _, _) in &f.series {
        out.push_str(&format!(" {name} |"));
    }
    out.push_str(&format!("\n|---|{}\n", "---|".repeat(f.series.len())));
    for (k, c) in f.categories.iter().enumerate() {
        out.push_str(&format!("| {c} |"));
        for (_, _, v) in &f.series {
            match v[k] {
                Some(s) if s.n == 0 => out.push_str(&format!(" {:.2} ± {:.2} |", s.mean, s.std)),
                Some(s) if s.n == 1 => out.push_str(&format!(" {:.2} |", s.mean)),
                Some(s) => out.push_str(&format!(" {:.2} ± {:.2} ({}) |", s.mean, s.std, s.n)),
                None => out.push_str(" – |"),
            }
        }
        out.push('\n');
    }
    out
}

/// A figure as a grouped bar chart with error bars (± std), as a PNG.
pub fn plot(f: &Figure, path: &Path) -> anyhow::Result<()> {
    let size = ((160 + 110 * f.categories.len() as u32).max(640), 480u32);
    plot::png(path, size, |root| {
        let err = |e: &dyn std::fmt::Display| plot::error(path, e);
        let n = f.categories.len() as f64;
        let top = f.series.iter().flat_map(|s| s.2.iter().flatten().map(|v| v.mean + v.std)).fold(0.0f64, f64::max);
        let top = if top > 0.5 { 1.0 } else { (top * 1.25).max(0.05) };
        let mut chart = ChartBuilder::on(root)
            .caption(&f.title, (FONT_FAMILY, 20))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..n, 0.0..top)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .disable_x_mesh()
            .light_line_style(RGBColor(235, 235, 235))
            .x_labels(0)
            .x_label_formatter(&|_| String::new())
            .y_desc("completion")
            .label_style((FONT_FAMILY, 14))
            .draw()
            .map_err(|e| err(&e))?;
        let k = f.series.len() as f64;
        let width = 0.8 / k;
        for (j, (name, color, values)) in f.series.iter().enumerate() {
            let left = |i: usize| i as f64 + 0.1 + j as f64 * width;
            let bars =
                values.iter().enumerate().filter_map(|(i, v)| v.map(|v| Rectangle::new([(left(i), 0.0), (left(i) + width * 0.9, v.mean)], color.filled())));
            chart
                .draw_series(bars)
                .map_err(|e| err(&e))?
                .label(name.as_str())
                .legend(move |(x, y)| Rectangle::new([(x, y - 5), (x + 10, y + 5)], color.filled()));
            let whiskers = values.iter().enumerate().filter_map(|(i, v)| {
                let x = left(i) + width * 0.45;
                v.filter(|v| v.std > 0.0).map(|v| PathElement::new(vec![(x, (v.mean - v.std).max(0.0)), (x, (v.mean + v.std).min(top))], BLACK.stroke_width(1)))
            });
            chart.draw_series(whiskers).map_err(|e| err(&e))?;
        }
        plot::legend(&mut chart, 13, path)?;
        // The categories under their bars, drawn on the whole area (the chart clips to its own).
        let style = TextStyle::from((FONT_FAMILY, 13))
            .pos(plotters::style::text_anchor::Pos::new(plotters::style::text_anchor::HPos::Center, plotters::style::text_anchor::VPos::Top));
        for (i, c) in f.categories.iter().enumerate() {
            let (x, y) = chart.backend_coord(&(i as f64 + 0.5, 0.0));
            root.draw(&Text::new(c.as_str(), (x, y + 8), &style)).map_err(|e| err(&e))?;
        }
        Ok(())
    })
}

/// Writes `DIR/report.md` and `DIR/plots/` from the results in `dir`, and prints the tables.
pub fn write(dir: &Path) -> anyhow::Result<()> {
    let mut figs = Vec::new();
    let mut head = String::new();
    if let Some(r) = Results::read(dir)? {
        let s = &r.scale;
        head.push_str(&format!(
            "Preset `{}`: {} combinations ({} observation × {} action × {} instruction spaces), {} expert episodes per combination, {} epochs ({} for a single-combination agent), {} evaluation episodes per combination; {} agents. Values are completion rates, mean ± standard deviation over combinations and seeds (and how many).\n\n",
            r.preset,
            s.combos().len(),
            s.observations.len(),
            s.actions.len(),
            s.instructions.len(),
            s.episodes,
            s.epochs,
            s.individual_epochs,
            s.eval_episodes,
            r.runs.len()
        ));
        figs.extend(figures(&r));
    }
    if let Some(r) = NewObservationResults::read(dir) {
        figs.push(new_observation_figure(&r));
    }
    if figs.is_empty() && head.is_empty() {
        return Err(UsageError(format!("{} holds no results of `coin experiment`", dir.display())).into());
    }
    let plots = dir.join("plots");
    std::fs::create_dir_all(&plots).with_context(|| format!("creating {}", plots.display()))?;
    let mut md = head;
    for f in &figs {
        md.push_str(&markdown(f));
        md.push_str(&format!("\n![{}](plots/{})\n\n", f.title, f.file));
        plot(f, &plots.join(f.file))?;
    }
    coin_modules::checkpoint::write_atomically(&dir.join("report.md"), md.as_bytes())?;
    println!("\n{md}");
    println!("The tables are in {}, the plots in {}.", dir.join("report.md").display(), plots.display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stats_are_the_population_mean_and_deviation() {
        let s = Stat::of(&[0.0, 1.0, 1.0, 0.0]).unwrap();
        assert_eq!((s.mean, s.std, s.n), (0.5, 0.5, 4));
        assert!(Stat::of(&[]).is_none());
    }

    #[test]
    fn single_combination_agents_are_compared_on_their_own_seed_s_hold_out() {
        let run = |experiment: &str, group: &str, seed: u64, trained_on: &[&str], completion: &[(&str, f64)]| RunResult {
            experiment: experiment.into(),
            group: group.into(),
            seed,
            trained_on: trained_on.iter().map(|c| c.to_string()).collect(),
            episodes: 1,
            epochs: 1,
            completion: completion.iter().map(|(c, v)| (c.to_string(), *v)).collect(),
        };
        let (a, b) = ("grid:cardinals:go_to", "list:cardinals:go_to");
        let mut r = Results { preset: "tiny".into(), scale: crate::holdout::Scale::of(coin_modules::Preset::Tiny), runs: Default::default() };
        // Seed 0 held out `a`, seed 1 `b`; every combination has an agent of each seed.
        r.runs.insert("random-25/seed-0".into(), run("random-holdout", "random-25", 0, &[b], &[(a, 0.5), (b, 0.5)]));
        r.runs.insert("random-25/seed-1".into(), run("random-holdout", "random-25", 1, &[a], &[(a, 0.5), (b, 0.5)]));
        for (seed, ra, rb) in [(0, 0.2, 0.9), (1, 0.8, 0.4)] {
            r.runs.insert(format!("individual/a/seed-{seed}"), run("individual", a, seed, &[a], &[(a, ra)]));
            r.runs.insert(format!("individual/b/seed-{seed}"), run("individual", b, seed, &[b], &[(b, rb)]));
        }
        let held = held_out_by(&r, "random-25");
        assert_eq!(held, vec![(0, a.parse().unwrap()), (1, b.parse().unwrap())]);
        // Seed 0's agent on `a` (0.2) and seed 1's on `b` (0.4), not every agent on both.
        let s = single(&r, &held).unwrap();
        assert!((s.mean - 0.3).abs() < 1e-9 && s.n == 2, "{s:?}");
        assert!(single(&r, &[(2, a.parse().unwrap())]).is_none(), "no agent of seed 2");
    }

    #[test]
    fn a_figure_becomes_a_table_and_a_png() {
        let f = Figure {
            file: "x.png",
            title: "t".into(),
            category: "held out",
            categories: vec!["25 %".into(), "50 %".into()],
            series: vec![("seen".into(), SEEN, vec![Stat::of(&[0.5, 0.7]), None])],
        };
        assert_eq!(markdown(&f), "**t**\n\n| held out | seen |\n|---|---|\n| 25 % | 0.60 ± 0.10 (2) |\n| 50 % | – |\n");
        let dir = tempfile::tempdir().unwrap();
        plot(&f, &dir.path().join("x.png")).unwrap();
        let png = std::fs::read(dir.path().join("x.png")).unwrap();
        assert_eq!(&png[1..4], b"PNG");
    }
}
