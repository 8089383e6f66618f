//! The figures decoded back: the PNG is read with the png crate and its
//! pixels checked, the SVG read as text.

use mdqn_plot::{Bar, Bars, Figure, LineChart, Series};

fn decode(bytes: &[u8]) -> (u32, u32, Vec<[u8; 3]>) {
    let dec = png::Decoder::new(std::io::Cursor::new(bytes));
    let mut r = dec.read_info().expect("a PNG header");
    let mut buf = vec![0; r.output_buffer_size().expect("size")];
    let info = r.next_frame(&mut buf).expect("the PNG's pixels");
    assert_eq!(info.color_type, png::ColorType::Rgb);
    let px = buf[..info.buffer_size()]
        .chunks(3)
        .map(|c| [c[0], c[1], c[2]])
        .collect();
    (info.width, info.height, px)
}

const BLUE: [u8; 3] = [31, 119, 180];
const RED: [u8; 3] = [214, 39, 40];

fn chart(series: Vec<Series>) -> LineChart {
    LineChart {
        title: "Accuracy per episode".into(),
        x_label: "episode".into(),
        y_label: "accuracy (%)".into(),
        y_range: (0.0, 1.0),
        percent: true,
        series,
        references: Vec::new(),
    }
}

/// The contents of every `<text>` element of an SVG.
fn texts(svg: &str) -> Vec<String> {
    svg.split("<text")
        .skip(1)
        .filter_map(|t| {
            let body = &t[t.find('>')? + 1..t.find("</text>")?];
            Some(body.trim().to_string())
        })
        .collect()
}

/// Pixel positions of one colour.
fn where_is(w: u32, px: &[[u8; 3]], c: [u8; 3]) -> Vec<(f64, f64)> {
    px.iter()
        .enumerate()
        .filter(|(_, p)| **p == c)
        .map(|(i, _)| ((i as u32 % w) as f64, (i as u32 / w) as f64))
        .collect()
}

#[test]
fn a_rising_and_a_falling_line_are_drawn_where_their_points_are() {
    let up = Series {
        name: "MDQN".into(),
        points: (0..=14).map(|k| (k as f64, k as f64 / 14.0)).collect(),
    };
    // Given out of order: drawn in increasing x all the same.
    let mut down: Vec<(f64, f64)> = (0..=14)
        .map(|k| (k as f64, 1.0 - k as f64 / 14.0))
        .collect();
    down.reverse();
    let c = chart(vec![
        up,
        Series {
            name: "grey".into(),
            points: down,
        },
    ]);
    let (w, h, px) = decode(&mdqn_plot::png(&c).unwrap());
    assert_eq!((w, h), c.size());
    for (colour, rising) in [(BLUE, true), (RED, false)] {
        let at = where_is(w, &px, colour);
        // Lines of 2 px and markers over some 600 px of plot (the legend's
        // sample adds a few).
        assert!(at.len() > 800, "{} pixels of {colour:?}", at.len());
        let n = at.len() as f64;
        let (mx, my) = at
            .iter()
            .fold((0.0, 0.0), |(a, b), p| (a + p.0 / n, b + p.1 / n));
        let cov: f64 = at.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum::<f64>() / n;
        // Image y grows downwards: a rising line has negative covariance.
        assert_eq!(cov < 0.0, rising, "covariance {cov} of {colour:?}");
    }
    // Text was rendered with the embedded font: dark pixels in the title band.
    let title_ink = px[..(w * 30) as usize]
        .iter()
        .filter(|p| p.iter().all(|&v| v < 100))
        .count();
    assert!(title_ink > 100, "{title_ink} dark pixels in the title band");
    // The corners are the white background.
    assert_eq!(px[0], [255, 255, 255]);
    assert_eq!(px[px.len() - 1], [255, 255, 255]);
}

#[test]
fn the_svg_names_the_title_axes_legend_and_percent_ticks() {
    let c = chart(vec![Series {
        name: "depth".into(),
        points: vec![(0.0, 0.2), (1.0, 0.5), (2.0, 0.45)],
    }]);
    let s = mdqn_plot::svg(&c).unwrap();
    assert!(s.starts_with("<svg"), "{}", &s[..40.min(s.len())]);
    let t = texts(&s);
    for text in [
        "Accuracy per episode",
        "episode",
        "accuracy (%)",
        "depth",
        "100",
        "50",
        "0",
        "1",
        "2",
    ] {
        assert!(
            t.iter().any(|x| x == text),
            "no text {text:?} in the SVG: {t:?}"
        );
    }
    // Whole-number x: no fractional ticks.
    assert!(!t.iter().any(|x| x == "0.5"), "{t:?}");
    assert!(
        s.contains("<polyline") || s.contains("<path"),
        "no line in the SVG"
    );
    // Three markers.
    assert!(s.matches("<circle").count() >= 3);
}

#[test]
fn penalties_are_labelled_as_decimals() {
    let c = LineChart {
        title: "Fig. 8".into(),
        x_label: "penalty".into(),
        y_label: "rate (%)".into(),
        y_range: (0.0, 1.0),
        percent: true,
        series: vec![Series {
            name: "true positive rate".into(),
            points: [0.0, -0.1, -0.2, -0.5, -1.0]
                .iter()
                .map(|&p| (p, 0.5))
                .collect(),
        }],
        references: Vec::new(),
    };
    let t = texts(&mdqn_plot::svg(&c).unwrap());
    for tick in ["-0.5", "-1", "0", "-0.2"] {
        assert!(t.iter().any(|x| x == tick), "no tick {tick}: {t:?}");
    }
}

#[test]
fn an_empty_chart_is_an_error_not_a_panic() {
    let c = chart(vec![]);
    assert!(matches!(
        mdqn_plot::png(&c),
        Err(mdqn_plot::PlotError::Empty(_))
    ));
    let c = chart(vec![Series {
        name: "x".into(),
        points: vec![],
    }]);
    assert!(mdqn_plot::svg(&c).is_err());
    // A single point still draws.
    let c = chart(vec![Series {
        name: "x".into(),
        points: vec![(3.0, 0.5)],
    }]);
    mdqn_plot::png(&c).unwrap();
}

fn bars() -> Bars {
    let names = ["wait", "look", "wave", "handshake"];
    let values = [0.1, 0.2, 0.6, 0.1];
    Bars {
        bars: (0..4)
            .map(|i| Bar {
                label: names[i].into(),
                value: values[i],
                chosen: i == 2,
                marked: i == 0,
            })
            .collect(),
    }
}

#[test]
fn the_chosen_bar_is_filled_and_tallest_where_its_value_is() {
    let b = bars();
    let (w, _, px) = decode(&mdqn_plot::png(&b).unwrap());
    let chosen = where_is(w, &px, BLUE);
    let pale = where_is(w, &px, [198, 219, 239]);
    assert!(!chosen.is_empty() && !pale.is_empty());
    let height = |at: &[(f64, f64)]| {
        let (a, b) = at
            .iter()
            .fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        b - a
    };
    // Bar 2 (0.6) is three times bar 1 (0.2), the tallest pale one.
    let ratio = height(&chosen) / height(&pale);
    assert!((ratio - 3.0).abs() < 0.2, "ratio {ratio}");
    // It stands third of four from the left.
    let cx = chosen.iter().map(|p| p.0).sum::<f64>() / chosen.len() as f64;
    assert!(
        cx > w as f64 * 0.5 && cx < w as f64 * 0.75,
        "centre {cx} of {w}"
    );
    let t = texts(&mdqn_plot::svg(&b).unwrap());
    for text in ["wait \u{2713}", "look", "0.60", "handshake"] {
        assert!(t.iter().any(|x| x == text), "no text {text:?}: {t:?}");
    }
}

#[test]
fn write_puts_both_files_and_names_a_missing_folder() {
    let dir = tempfile::tempdir().unwrap();
    let [svg, png] = mdqn_plot::write(&bars(), dir.path(), "q").unwrap();
    assert!(std::fs::read_to_string(svg).unwrap().contains("<svg"));
    decode(&std::fs::read(png).unwrap());
    let err = mdqn_plot::write(&bars(), &dir.path().join("absent"), "q").unwrap_err();
    assert!(err.to_string().contains("absent"), "{err}");
}

#[test]
fn a_reference_line_is_flat_at_its_height_and_named() {
    let mut c = chart(vec![Series {
        name: "MDQN".into(),
        points: (0..=14).map(|k| (k as f64, k as f64 / 14.0)).collect(),
    }]);
    c.references = vec![("always wait".into(), 0.8)];
    let (w, h, px) = decode(&mdqn_plot::png(&c).unwrap());
    // Its colour, row by row, within the plot (the legend stands right).
    let mut rows = vec![Vec::new(); h as usize];
    for (x, y) in where_is(w, &px, [90, 90, 90]) {
        if x < (w - 170) as f64 {
            rows[y as usize].push(x);
        }
    }
    let (row, xs) = rows.iter().enumerate().max_by_key(|r| r.1.len()).unwrap();
    // Dashes across some 600 px of plot, 8 px of each 13 drawn.
    assert!(xs.len() > 300, "{} pixels in row {row}", xs.len());
    let gaps = xs.windows(2).filter(|p| p[1] - p[0] > 2.0).count();
    assert!(gaps > 20, "{gaps} gaps: not dashed");
    // 80 % of the way up the y axis: well above the image's middle.
    assert!(row < 160, "at row {row}");
    let t = texts(&mdqn_plot::svg(&c).unwrap());
    assert!(t.iter().any(|x| x == "always wait"), "{t:?}");
}
