//! mdqn's figures, drawn with plotters and written both as SVG (for pages)
//! and as PNG (for anything that shows pictures): line charts such as the
//! paper's Fig. 4 (accuracy per episode) and Fig. 8 (rates against the
//! failure penalty), and the bars of one decision's Q-values as in Fig. 5.
//!
//! Text is set in DejaVu Sans, embedded in the binary, so a PNG looks the
//! same on a machine without fonts.

use std::path::{Path, PathBuf};
use std::sync::OnceLock;

use plotters::coord::Shift;
use plotters::prelude::*;

/// What went wrong drawing or writing a figure.
#[derive(Debug, thiserror::Error)]
pub enum PlotError {
    /// The embedded font could not be registered with plotters.
    #[error("the embedded DejaVu Sans font could not be loaded")]
    Font,
    /// plotters could not draw the figure.
    #[error("drawing the figure: {0}")]
    Draw(String),
    /// The figure has nothing to draw.
    #[error("the figure {0:?} has no points to draw")]
    Empty(String),
    /// Encoding the PNG failed.
    #[error("encoding the PNG: {0}")]
    Png(#[from] png::EncodingError),
    /// Writing a file failed.
    #[error("writing {path}: {source}")]
    Write {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
}

/// Colours of successive series (and of the chosen bar).
const PALETTE: [RGBColor; 5] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
];

fn fonts() -> Result<(), PlotError> {
    static REGISTERED: OnceLock<bool> = OnceLock::new();
    let ok = *REGISTERED.get_or_init(|| {
        plotters::style::register_font("sans-serif", FontStyle::Normal, dejavu::sans::regular())
            .is_ok()
            && plotters::style::register_font("sans-serif", FontStyle::Bold, dejavu::sans::bold())
                .is_ok()
    });
    ok.then_some(()).ok_or(PlotError::Font)
}

/// Something that can be drawn on any plotters backend.
pub trait Figure {
    /// Width and height in pixels.
    fn size(&self) -> (u32, u32);
    /// Draws the figure on the whole of `area`.
    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), PlotError>;
}

fn drawing<E: std::error::Error + Send + Sync>(e: DrawingAreaErrorKind<E>) -> PlotError {
    PlotError::Draw(e.to_string())
}

/// The figure as an SVG document.
pub fn svg(figure: &impl Figure) -> Result<String, PlotError> {
    fonts()?;
    let mut out = String::new();
    {
        let area = SVGBackend::with_string(&mut out, figure.size()).into_drawing_area();
        figure.draw(&area)?;
        area.present().map_err(drawing)?;
    }
    Ok(out)
}

/// The figure as an 8-bit RGB PNG.
pub fn png(figure: &impl Figure) -> Result<Vec<u8>, PlotError> {
    fonts()?;
    let (w, h) = figure.size();
    let mut rgb = vec![255u8; w as usize * h as usize * 3];
    {
        let area = BitMapBackend::with_buffer(&mut rgb, (w, h)).into_drawing_area();
        figure.draw(&area)?;
        area.present().map_err(drawing)?;
    }
    let mut out = Vec::new();
    let mut enc = png::Encoder::new(&mut out, w, h);
    enc.set_color(png::ColorType::Rgb);
    enc.set_depth(png::BitDepth::Eight);
    let mut writer = enc.write_header()?;
    writer.write_image_data(&rgb)?;
    writer.finish()?;
    Ok(out)
}

/// Writes `<dir>/<stem>.svg` and `<dir>/<stem>.png`; returns their paths.
pub fn write(figure: &impl Figure, dir: &Path, stem: &str) -> Result<[PathBuf; 2], PlotError> {
    let paths = [
        dir.join(format!("{stem}.svg")),
        dir.join(format!("{stem}.png")),
    ];
    let put = |path: &PathBuf, bytes: &[u8]| {
        std::fs::write(path, bytes).map_err(|source| PlotError::Write {
            path: path.clone(),
            source,
        })
    };
    put(&paths[0], svg(figure)?.as_bytes())?;
    put(&paths[1], &png(figure)?)?;
    Ok(paths)
}

/// One line of a [`LineChart`].
#[derive(Clone, Debug)]
pub struct Series {
    /// Its name in the legend.
    pub name: String,
    /// Its points (x, y); drawn in increasing x.
    pub points: Vec<(f64, f64)>,
}

/// Lines with a marker at every point, a legend and labelled axes.
#[derive(Clone, Debug)]
pub struct LineChart {
    /// Title above the plot.
    pub title: String,
    /// Label of the x axis.
    pub x_label: String,
    /// Label of the y axis.
    pub y_label: String,
    /// The y axis spans this range.
    pub y_range: (f64, f64),
    /// The y values are fractions, labelled as percentages.
    pub percent: bool,
    /// The lines.
    pub series: Vec<Series>,
    /// Horizontal lines to read the series against (a baseline, say): the
    /// legend's name and the height, drawn dashed in dark grey.
    pub references: Vec<(String, f64)>,
}

/// The colour of [`LineChart::references`].
const REFERENCE: RGBColor = RGBColor(90, 90, 90);

/// A tick label: integers as integers, others with at most two decimals.
fn tick(v: f64) -> String {
    let s = format!("{v:.2}");
    let s = s.trim_end_matches('0').trim_end_matches('.');
    if s == "-0" {
        "0".into()
    } else {
        s.into()
    }
}

/// A [`LineChart`] whose points carry an interval each (a 95 % confidence
/// interval over seeds, say), drawn as a band around each line and a bar
/// at each point.
#[derive(Clone, Debug)]
pub struct IntervalChart {
    /// The lines.
    pub chart: LineChart,
    /// For each series, (x, low, high) of its points.
    pub intervals: Vec<Vec<(f64, f64, f64)>>,
}

impl Figure for IntervalChart {
    fn size(&self) -> (u32, u32) {
        self.chart.size()
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        self.chart.draw_with(area, &self.intervals)
    }
}

impl Figure for LineChart {
    fn size(&self) -> (u32, u32) {
        (860, 440)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        self.draw_with(area, &[])
    }
}

impl LineChart {
    fn draw_with<DB: DrawingBackend>(
        &self,
        area: &DrawingArea<DB, Shift>,
        intervals: &[Vec<(f64, f64, f64)>],
    ) -> Result<(), PlotError> {
        let xs = self
            .series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.0));
        let (lo, hi) = xs.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
        if !lo.is_finite() || !hi.is_finite() {
            return Err(PlotError::Empty(self.title.clone()));
        }
        // Whole-number x (episodes) gets a tick per whole number.
        let whole = self
            .series
            .iter()
            .all(|s| s.points.iter().all(|p| p.0.fract() == 0.0));
        let x_ticks = if whole {
            ((hi - lo) as usize + 1).min(15)
        } else {
            12
        };
        let pad = if hi > lo { (hi - lo) * 0.04 } else { 0.5 };
        let (y0, y1) = self.y_range;
        area.fill(&WHITE).map_err(drawing)?;
        // The legend stands beside the plot, where it hides no point.
        let (plot, legend) = area.split_horizontally(area.dim_in_pixel().0 - 170);
        let mut chart = ChartBuilder::on(&plot)
            .caption(&self.title, ("sans-serif", 18))
            .margin(14)
            .x_label_area_size(44)
            .y_label_area_size(58)
            .build_cartesian_2d(lo - pad..hi + pad, y0..y1)
            .map_err(drawing)?;
        let percent = self.percent;
        let y_fmt = move |v: &f64| {
            if percent {
                tick(v * 100.0)
            } else {
                tick(*v)
            }
        };
        chart
            .configure_mesh()
            .x_desc(&self.x_label)
            .y_desc(&self.y_label)
            .x_label_formatter(&|v| tick(*v))
            .y_label_formatter(&y_fmt)
            .x_labels(x_ticks)
            .y_labels(11)
            .label_style(("sans-serif", 13))
            .axis_desc_style(("sans-serif", 14))
            .light_line_style(TRANSPARENT)
            .bold_line_style(RGBColor(215, 215, 215))
            .draw()
            .map_err(drawing)?;
        let label = ("sans-serif", 13).into_font();
        for (i, band) in intervals.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            let clamp = |v: f64| v.clamp(y0, y1);
            let mut band = band.clone();
            band.sort_by(|a, b| a.0.total_cmp(&b.0));
            let outline: Vec<(f64, f64)> = band
                .iter()
                .map(|p| (p.0, clamp(p.2)))
                .chain(band.iter().rev().map(|p| (p.0, clamp(p.1))))
                .collect();
            chart
                .draw_series([Polygon::new(outline, colour.mix(0.15).filled())])
                .map_err(drawing)?;
            // A bar with caps at each point.
            let cap = if hi > lo { (hi - lo) * 0.008 } else { 0.01 };
            for &(x, lo, hi) in &band {
                let (lo, hi) = (clamp(lo), clamp(hi));
                let lines = [
                    vec![(x, lo), (x, hi)],
                    vec![(x - cap, lo), (x + cap, lo)],
                    vec![(x - cap, hi), (x + cap, hi)],
                ];
                chart
                    .draw_series(
                        lines
                            .into_iter()
                            .map(|l| PathElement::new(l, colour.stroke_width(1))),
                    )
                    .map_err(drawing)?;
            }
        }
        for (i, s) in self.series.iter().enumerate() {
            let colour = PALETTE[i % PALETTE.len()];
            let mut pts = s.points.clone();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            chart
                .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))
                .map_err(drawing)?;
            chart
                .draw_series(pts.iter().map(|&p| Circle::new(p, 3, colour.filled())))
                .map_err(drawing)?;
            let y = 60 + 22 * i as i32;
            legend
                .draw(&PathElement::new(
                    vec![(8, y), (30, y)],
                    colour.stroke_width(2),
                ))
                .map_err(drawing)?;
            legend
                .draw(&Text::new(s.name.clone(), (36, y - 7), label.clone()))
                .map_err(drawing)?;
        }
        for (k, (name, v)) in self.references.iter().enumerate() {
            let style = REFERENCE.stroke_width(2);
            chart
                .draw_series(DashedLineSeries::new(
                    [(lo - pad, *v), (hi + pad, *v)],
                    8,
                    5,
                    style,
                ))
                .map_err(drawing)?;
            let y = 60 + 22 * (self.series.len() + k) as i32;
            legend
                .draw(&PathElement::new(vec![(8, y), (16, y)], style))
                .map_err(drawing)?;
            legend
                .draw(&PathElement::new(vec![(22, y), (30, y)], style))
                .map_err(drawing)?;
            legend
                .draw(&Text::new(name.clone(), (36, y - 7), label.clone()))
                .map_err(drawing)?;
        }
        Ok(())
    }
}

/// One bar of [`Bars`].
#[derive(Clone, Debug)]
pub struct Bar {
    /// The label under it.
    pub label: String,
    /// Its height.
    pub value: f64,
    /// Drawn in full colour (the chosen action); the others are pale.
    pub chosen: bool,
    /// Marked with a tick under its label (an appropriate action).
    pub marked: bool,
}

/// A small bar chart: the normalised Q-values of one decision, as in the
/// paper's Fig. 5, the chosen action filled and the appropriate ones ticked.
#[derive(Clone, Debug)]
pub struct Bars {
    /// The bars, left to right.
    pub bars: Vec<Bar>,
}

impl Figure for Bars {
    fn size(&self) -> (u32, u32) {
        (260, 150)
    }

    fn draw<DB: DrawingBackend>(&self, area: &DrawingArea<DB, Shift>) -> Result<(), PlotError> {
        if self.bars.is_empty() {
            return Err(PlotError::Empty("bars".into()));
        }
        let top = self
            .bars
            .iter()
            .map(|b| b.value)
            .fold(0.0f64, f64::max)
            .max(1e-6)
            * 1.2;
        area.fill(&WHITE).map_err(drawing)?;
        let n = self.bars.len() as f64;
        let mut chart = ChartBuilder::on(area)
            .margin(6)
            .x_label_area_size(0)
            .y_label_area_size(0)
            .build_cartesian_2d(0.0..n, -0.32 * top..top)
            .map_err(drawing)?;
        let small: FontDesc<'static> = ("sans-serif", 12).into_font();
        for (i, b) in self.bars.iter().enumerate() {
            let x = i as f64;
            let style = if b.chosen {
                PALETTE[0].filled()
            } else {
                RGBColor(198, 219, 239).filled()
            };
            let v = b.value.max(0.0);
            chart
                .draw_series([Rectangle::new([(x + 0.12, 0.0), (x + 0.88, v)], style)])
                .map_err(drawing)?;
            let centre = |t: &str, y: f64, f: &FontDesc<'static>| {
                let style = TextStyle::from(f.clone());
                let (w, _) = area.estimate_text_size(t, &style).unwrap_or((0, 0));
                let (px, py) = chart.backend_coord(&(x + 0.5, y));
                Text::new(t.to_string(), (px - w as i32 / 2, py), style)
            };
            let value = centre(&format!("{:.2}", b.value), v + 0.16 * top, &small);
            let label = if b.marked {
                format!("{} \u{2713}", b.label)
            } else {
                b.label.clone()
            };
            let font = if b.marked {
                small.clone().style(FontStyle::Bold)
            } else {
                small.clone()
            };
            let label = centre(&label, -0.06 * top, &font);
            area.draw(&value).map_err(drawing)?;
            area.draw(&label).map_err(drawing)?;
        }
        Ok(())
    }
}
