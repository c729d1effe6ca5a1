//! The published figures printed beside ours, in one table, each with its source.
//!
//! Source: A. Thabit, M. Benmahdjoub, R. Jinabade, H. S. Salim, M.-L. C. van Veelen,
//! M. G. van Vledder, E. B. Wolvius, T. van Walsum, "SurgNavAR: An Augmented Reality Surgical
//! Navigation Framework for Optical See-Through Head Mounted Displays", arXiv:2603.29990v1
//! (2026). Only figures we could read with certainty are given; the per-cell values of the
//! paper's tables were not available to us, and such cells print `n/a` rather than a guess.

/// One published figure.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperFigure {
    /// What it measures (matches the experiment's key).
    pub key: &'static str,
    /// The value as published (`None`: not available, printed `n/a`).
    pub value: Option<&'static str>,
    /// Where it is stated.
    pub source: &'static str,
}

const ABSTRACT: &str = "SurgNavAR, arXiv:2603.29990v1, abstract";
const QUOTED_SECOND_HAND: &str = "SurgNavAR results as quoted second-hand, not read in the paper (best headset calibration; NDI reference)";

/// Every published figure the tables refer to.
pub const PAPER_FIGURES: &[PaperFigure] = &[
    PaperFigure {
        key: "calibration.tip.overall",
        value: Some("≈1 mm (mean tool-tip calibration)"),
        source: ABSTRACT,
    },
    PaperFigure {
        key: "calibration.calibrator.best",
        value: Some("1.0 mm / 0.9° (best on a headset)"),
        source: QUOTED_SECOND_HAND,
    },
    PaperFigure {
        key: "calibration.ndi",
        value: Some("0.58 mm (NDI optical tracker)"),
        source: QUOTED_SECOND_HAND,
    },
    PaperFigure {
        key: "calibration.pivot",
        value: None,
        source: ABSTRACT,
    },
    PaperFigure {
        key: "calibration.marker-to-marker",
        value: None,
        source: ABSTRACT,
    },
    PaperFigure {
        key: "registration.overall",
        value: Some("≈3 mm (registration accuracy)"),
        source: ABSTRACT,
    },
    PaperFigure {
        key: "catheter.targeting",
        value: Some("< 5 mm (targeting, needle insertion)"),
        source: ABSTRACT,
    },
    PaperFigure {
        key: "rib.targeting",
        value: Some("< 5 mm (targeting, rib fracture localization)"),
        source: ABSTRACT,
    },
];

/// The published value for `key`, or `n/a`.
pub fn paper_value(key: &str) -> &'static str {
    PAPER_FIGURES
        .iter()
        .find(|f| f.key == key)
        .and_then(|f| f.value)
        .unwrap_or("n/a")
}

/// The table of sources, for the report.
pub fn sources() -> Vec<String> {
    PAPER_FIGURES
        .iter()
        .filter(|f| f.value.is_some())
        .map(|f| format!("{}: {} — {}", f.key, f.value.unwrap_or("n/a"), f.source))
        .collect()
}

#[cfg(test)]
mod tests {
    #[test]
    fn unknown_figures_read_not_available() {
        assert_eq!(super::paper_value("calibration.pivot"), "n/a");
        assert_eq!(super::paper_value("no.such.key"), "n/a");
        assert!(super::paper_value("registration.overall").contains('3'));
    }
}
