//! `study.png`: success rate against the K the policy runs with, one series per family of
//! variants (the method at each H, each world-model control, a checkpoint evaluated at other
//! K), pooled over seeds with 95 % Wilson intervals, each seed's rate as a small dot.

use std::collections::BTreeMap;
use std::path::Path;

use plotters::prelude::*;

use super::report::StudyReport;

/// A variant's family: its label with the `K=..` part taken out.
fn family(variant: &str) -> String {
    if let Some(base) = variant.strip_suffix(" + CRG-PRL") {
        return format!("{} + CRG-PRL", family(base));
    }
    if let Some((base, eval)) = variant.split_once(" (eval: ") {
        return format!("{} (eval: {eval}", family(base));
    }
    let rest = variant.split_once(", ").map(|(_, r)| r).unwrap_or("");
    let eval = variant.contains("(eval K=");
    match (eval, rest.is_empty()) {
        (true, _) => format!(
            "{} checkpoint at other K",
            variant.split(' ').next().unwrap_or("")
        ),
        (false, true) => "method".into(),
        (false, false) => rest.to_string(),
    }
}

pub fn plot(report: &StudyReport, path: &Path) -> anyhow::Result<()> {
    let mut families: BTreeMap<String, Vec<usize>> = BTreeMap::new();
    for (i, v) in report.variants.iter().enumerate() {
        families.entry(family(&v.variant)).or_default().push(i);
    }
    let max_k = report
        .variants
        .iter()
        .map(|v| v.eval_k)
        .max()
        .unwrap_or(4)
        .max(1);
    let root = BitMapBackend::new(path, (900, 560)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Success against refinement rounds K (95% Wilson)",
            ("sans-serif", 22),
        )
        .margin(16)
        .x_label_area_size(44)
        .y_label_area_size(54)
        .build_cartesian_2d(-0.5f64..(max_k as f64 + 0.5), 0f64..1.0)?;
    chart
        .configure_mesh()
        .x_desc("K at evaluation")
        .y_desc("success rate")
        .x_labels(max_k + 1)
        .x_label_formatter(&|x| format!("{x:.0}"))
        .draw()?;
    let n = families.len().max(1) as f64;
    for (fi, (name, idx)) in families.iter().enumerate() {
        let color = Palette99::pick(fi).to_rgba();
        let dx = (fi as f64 - (n - 1.0) / 2.0) * 0.08;
        let mut pts: Vec<(f64, f64)> = idx
            .iter()
            .map(|&i| {
                let v = &report.variants[i];
                (v.eval_k as f64 + dx, v.success_rate)
            })
            .collect();
        pts.sort_by(|a, b| a.0.total_cmp(&b.0));
        chart
            .draw_series(LineSeries::new(pts.clone(), color.stroke_width(2)))?
            .label(name.clone())
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 18, y)], color.stroke_width(3))
            });
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 5, color.filled())))?;
        for &i in idx {
            let v = &report.variants[i];
            let x = v.eval_k as f64 + dx;
            chart.draw_series(std::iter::once(PathElement::new(
                vec![(x, v.wilson95.0), (x, v.wilson95.1)],
                color.stroke_width(1),
            )))?;
            let seeds = report.arms.iter().filter(|a| v.arms.contains(&a.name));
            chart.draw_series(
                seeds.map(|a| Circle::new((x + 0.03, a.success_rate), 2, color.mix(0.6).filled())),
            )?;
        }
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.85))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperLeft)
        .draw()?;
    root.present()?;
    Ok(())
}

#[cfg(test)]
mod tests {
    #[test]
    fn families() {
        assert_eq!(super::family("K=4"), "method");
        assert_eq!(super::family("K=4, zeros future"), "zeros future");
        assert_eq!(super::family("K=4, H=20"), "H=20");
        assert_eq!(super::family("K=4 (eval K=0)"), "K=4 checkpoint at other K");
        assert_eq!(super::family("K=4 + CRG-PRL"), "method + CRG-PRL");
        assert_eq!(
            super::family("K=4 (eval: zeros future)"),
            "method (eval: zeros future)"
        );
    }
}
