//! Small SVG charts (line charts and bar histograms) for loss curves and
//! prefix-length histograms. SVG text is laid out by the viewer, so no font is
//! bundled or measured here.

use std::fmt::Write;

const WIDTH: f64 = 720.0;
const HEIGHT: f64 = 420.0;
const LEFT: f64 = 70.0;
const RIGHT: f64 = 150.0;
const TOP: f64 = 40.0;
const BOTTOM: f64 = 50.0;
const COLOURS: [&str; 6] = ["#1f77b4", "#d62728", "#2ca02c", "#9467bd", "#ff7f0e", "#17becf"];

/// One named series of `(x, y)` points.
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Points in x order; non-finite values are skipped.
    pub points: Vec<(f64, f64)>,
}

/// A line chart.
#[derive(Clone, Debug, PartialEq)]
pub struct LineChart {
    /// Title above the plot.
    pub title: String,
    /// Horizontal axis label.
    pub x_label: String,
    /// Vertical axis label.
    pub y_label: String,
    /// The lines.
    pub series: Vec<Series>,
}

impl LineChart {
    /// The chart as an SVG document.
    pub fn to_svg(&self) -> String {
        let finite = |&(x, y): &(f64, f64)| x.is_finite() && y.is_finite();
        let all: Vec<(f64, f64)> =
            self.series.iter().flat_map(|s| s.points.iter().copied()).filter(finite).collect();
        let (x0, x1) = bounds(all.iter().map(|p| p.0));
        let (y0, y1) = bounds(all.iter().map(|p| p.1));
        let mut svg = header(&self.title);
        axes(&mut svg, (x0, x1), (y0, y1), &self.x_label, &self.y_label);
        for (i, series) in self.series.iter().enumerate() {
            let colour = COLOURS[i % COLOURS.len()];
            let points: Vec<String> = series
                .points
                .iter()
                .filter(|p| finite(p))
                .map(|&(x, y)| format!("{:.1},{:.1}", sx(x, x0, x1), sy(y, y0, y1)))
                .collect();
            if points.len() == 1 {
                let (x, y) = points[0].split_once(',').expect("formatted above");
                let _ = writeln!(svg, r#"<circle cx="{x}" cy="{y}" r="3" fill="{colour}"/>"#);
            } else {
                let _ = writeln!(
                    svg,
                    r#"<polyline fill="none" stroke="{colour}" stroke-width="1.5" points="{}"/>"#,
                    points.join(" ")
                );
            }
            let ly = TOP + 14.0 + 18.0 * i as f64;
            let lx = WIDTH - RIGHT + 12.0;
            let _ = writeln!(
                svg,
                r#"<line x1="{lx}" y1="{ly}" x2="{}" y2="{ly}" stroke="{colour}" stroke-width="2"/><text x="{}" y="{}" font-size="12">{}</text>"#,
                lx + 18.0,
                lx + 24.0,
                ly + 4.0,
                escape(&series.name)
            );
        }
        svg.push_str("</svg>\n");
        svg
    }
}

/// A bar histogram over labelled bins.
#[derive(Clone, Debug, PartialEq)]
pub struct Histogram {
    /// Title above the plot.
    pub title: String,
    /// Horizontal axis label.
    pub x_label: String,
    /// Bin labels, in order.
    pub bins: Vec<String>,
    /// Count per bin.
    pub counts: Vec<u64>,
}

impl Histogram {
    /// The histogram as an SVG document.
    pub fn to_svg(&self) -> String {
        let n = self.counts.len().max(1);
        let top = self.counts.iter().copied().max().unwrap_or(0).max(1) as f64;
        let mut svg = header(&self.title);
        axes(&mut svg, (0.0, n as f64), (0.0, top), &self.x_label, "count");
        let plot_w = WIDTH - LEFT - RIGHT;
        let bar = plot_w / n as f64;
        // Label every bin when they fit, else about twelve of them.
        let label_every = n.div_ceil(12).max(1);
        for (i, &count) in self.counts.iter().enumerate() {
            let x = LEFT + bar * i as f64;
            let y = sy(count as f64, 0.0, top);
            let _ = writeln!(
                svg,
                r#"<rect x="{:.1}" y="{y:.1}" width="{:.1}" height="{:.1}" fill="{}"/>"#,
                x + 0.5,
                (bar - 1.0).max(0.5),
                HEIGHT - BOTTOM - y,
                if i == 0 { COLOURS[1] } else { COLOURS[0] }
            );
            if i % label_every == 0 {
                let _ = writeln!(
                    svg,
                    r#"<text x="{:.1}" y="{}" font-size="10" text-anchor="middle">{}</text>"#,
                    x + bar / 2.0,
                    HEIGHT - BOTTOM + 28.0,
                    escape(self.bins.get(i).map_or("", String::as_str))
                );
            }
        }
        svg.push_str("</svg>\n");
        svg
    }
}

fn header(title: &str) -> String {
    format!(
        "<svg xmlns=\"http://www.w3.org/2000/svg\" width=\"{WIDTH}\" height=\"{HEIGHT}\" viewBox=\"0 0 {WIDTH} {HEIGHT}\" font-family=\"sans-serif\">\n<rect width=\"100%\" height=\"100%\" fill=\"white\"/>\n<text x=\"{}\" y=\"24\" font-size=\"15\" text-anchor=\"middle\">{}</text>\n",
        LEFT + (WIDTH - LEFT - RIGHT) / 2.0,
        escape(title)
    )
}

fn axes(svg: &mut String, (x0, x1): (f64, f64), (y0, y1): (f64, f64), x_label: &str, y_label: &str) {
    let (left, right, top, bottom) = (LEFT, WIDTH - RIGHT, TOP, HEIGHT - BOTTOM);
    let _ = writeln!(
        svg,
        r#"<polyline fill="none" stroke="black" points="{left},{top} {left},{bottom} {right},{bottom}"/>"#
    );
    for i in 0..=4 {
        let v = y0 + (y1 - y0) * f64::from(i) / 4.0;
        let y = sy(v, y0, y1);
        let _ = writeln!(
            svg,
            r##"<line x1="{left}" y1="{y:.1}" x2="{right}" y2="{y:.1}" stroke="#ddd"/><text x="{}" y="{:.1}" font-size="11" text-anchor="end">{}</text>"##,
            left - 6.0,
            y + 4.0,
            tick(v)
        );
        let xv = x0 + (x1 - x0) * f64::from(i) / 4.0;
        let _ = writeln!(
            svg,
            r#"<text x="{:.1}" y="{}" font-size="11" text-anchor="middle">{}</text>"#,
            sx(xv, x0, x1),
            bottom + 14.0,
            tick(xv)
        );
    }
    let _ = writeln!(
        svg,
        r#"<text x="{:.1}" y="{}" font-size="12" text-anchor="middle">{}</text>"#,
        left + (right - left) / 2.0,
        HEIGHT - 6.0,
        escape(x_label)
    );
    let _ = writeln!(
        svg,
        r#"<text x="16" y="{:.1}" font-size="12" text-anchor="middle" transform="rotate(-90 16 {:.1})">{}</text>"#,
        top + (bottom - top) / 2.0,
        top + (bottom - top) / 2.0,
        escape(y_label)
    );
}

fn bounds(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi - lo < 1e-12 { (lo - 0.5, hi + 0.5) } else { (lo, hi) }
}

fn sx(x: f64, x0: f64, x1: f64) -> f64 {
    LEFT + (x - x0) / (x1 - x0) * (WIDTH - LEFT - RIGHT)
}

fn sy(y: f64, y0: f64, y1: f64) -> f64 {
    HEIGHT - BOTTOM - (y - y0) / (y1 - y0) * (HEIGHT - TOP - BOTTOM)
}

fn tick(v: f64) -> String {
    if v.abs() >= 1000.0 || (v.fract() == 0.0 && v.abs() < 1e6) {
        format!("{v:.0}")
    } else if v.abs() >= 1.0 {
        format!("{v:.2}")
    } else {
        format!("{v:.3}")
    }
}

fn escape(text: &str) -> String {
    text.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn charts_place_every_finite_point() {
        let chart = LineChart {
            title: "loss <train>".into(),
            x_label: "step".into(),
            y_label: "loss".into(),
            series: vec![Series {
                name: "loss".into(),
                points: vec![(1.0, 2.0), (2.0, f64::NAN), (3.0, 1.0)],
            }],
        };
        let svg = chart.to_svg();
        assert!(svg.contains("loss &lt;train&gt;"));
        let polyline = svg.lines().find(|l| l.contains("stroke-width=\"1.5\"")).unwrap();
        assert_eq!(polyline.matches(',').count(), 2, "{polyline}");
        let histogram = Histogram {
            title: "prefix".into(),
            x_label: "n".into(),
            bins: vec!["STOP".into(), "1".into()],
            counts: vec![3, 5],
        };
        assert_eq!(histogram.to_svg().matches("<rect x=").count(), 2);
    }
}
