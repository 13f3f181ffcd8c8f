//! Parsing a `/metrics` scrape (the Prometheus text format 0.0.4) into samples and types.

use std::collections::{BTreeMap, BTreeSet};

use crate::error::HarnessError;

/// One sample of a scrape.
#[derive(Debug, Clone, PartialEq)]
pub struct MetricSample {
    /// Metric name (with `_bucket`, `_sum`, `_count` for histograms).
    pub name: String,
    /// Labels.
    pub labels: BTreeMap<String, String>,
    /// Value.
    pub value: f64,
}

/// A parsed `/metrics` text (the Prometheus text format 0.0.4).
#[derive(Debug, Clone, Default)]
pub struct Scrape {
    /// The samples, in order.
    pub samples: Vec<MetricSample>,
    /// `# TYPE` of each family.
    pub types: BTreeMap<String, String>,
    /// The text.
    pub text: String,
}

impl Scrape {
    /// Parses the text format.
    pub fn parse(text: &str) -> Result<Scrape, HarnessError> {
        let mut s = Scrape {
            text: text.to_string(),
            ..Scrape::default()
        };
        for (i, line) in text.lines().enumerate() {
            let bad = |why: &'static str| HarnessError::Metrics {
                line_no: i + 1,
                line: line.to_string(),
                why,
            };
            if line.trim().is_empty() {
                continue;
            }
            if let Some(rest) = line.strip_prefix("# TYPE ") {
                let (name, kind) = rest
                    .split_once(' ')
                    .ok_or_else(|| bad("TYPE without a type"))?;
                s.types.insert(name.to_string(), kind.trim().to_string());
                continue;
            }
            if line.starts_with('#') {
                continue;
            }
            let (series, value) = line.rsplit_once(' ').ok_or_else(|| bad("no value"))?;
            let value: f64 = match value {
                "+Inf" => f64::INFINITY,
                "-Inf" => f64::NEG_INFINITY,
                v => v.parse().map_err(|_| bad("the value is not a number"))?,
            };
            let (name, labels) = match series.split_once('{') {
                None => (series.to_string(), BTreeMap::new()),
                Some((name, rest)) => {
                    let inner = rest
                        .strip_suffix('}')
                        .ok_or_else(|| bad("no closing brace"))?;
                    (
                        name.to_string(),
                        parse_labels(inner).ok_or_else(|| bad("bad labels"))?,
                    )
                }
            };
            s.samples.push(MetricSample {
                name,
                labels,
                value,
            });
        }
        Ok(s)
    }

    /// The value of the series `name{labels}` (labels given must match; others may exist).
    pub fn get(&self, name: &str, labels: &[(&str, &str)]) -> Option<f64> {
        self.samples
            .iter()
            .find(|m| {
                m.name == name
                    && labels
                        .iter()
                        .all(|(k, v)| m.labels.get(*k).map(String::as_str) == Some(*v))
            })
            .map(|m| m.value)
    }

    /// The sum over every series of `name` matching `labels`.
    pub fn sum(&self, name: &str, labels: &[(&str, &str)]) -> f64 {
        self.samples
            .iter()
            .filter(|m| {
                m.name == name
                    && labels
                        .iter()
                        .all(|(k, v)| m.labels.get(*k).map(String::as_str) == Some(*v))
            })
            .map(|m| m.value)
            .sum()
    }

    /// Every sample name in the scrape.
    pub fn names(&self) -> BTreeSet<String> {
        self.samples.iter().map(|m| m.name.clone()).collect()
    }
}

fn parse_labels(mut s: &str) -> Option<BTreeMap<String, String>> {
    let mut out = BTreeMap::new();
    loop {
        s = s.trim_start_matches(',').trim_start();
        if s.is_empty() {
            return Some(out);
        }
        let (k, rest) = s.split_once("=\"")?;
        let mut v = String::new();
        let mut chars = rest.char_indices();
        let end = loop {
            let (i, c) = chars.next()?;
            match c {
                '\\' => match chars.next()?.1 {
                    'n' => v.push('\n'),
                    o => v.push(o),
                },
                '"' => break i,
                o => v.push(o),
            }
        };
        out.insert(k.trim().to_string(), v);
        s = &rest[end + 1..];
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scrape_parses_labels_types_and_special_values() {
        let s = Scrape::parse(
            "# HELP a_total x\n# TYPE a_total counter\na_total{l=\"x\\\"y\",m=\"z\"} 3\nb +Inf\nc_bucket{le=\"0.5\"} 1e-3\n",
        )
        .unwrap();
        assert_eq!(s.types.get("a_total").map(String::as_str), Some("counter"));
        assert_eq!(s.get("a_total", &[("l", "x\"y"), ("m", "z")]), Some(3.0));
        assert_eq!(s.get("a_total", &[("m", "other")]), None);
        assert_eq!(s.get("b", &[]), Some(f64::INFINITY));
        assert_eq!(s.get("c_bucket", &[("le", "0.5")]), Some(1e-3));
        assert!(Scrape::parse("novalue\n").is_err());
        assert!(Scrape::parse("x{l=\"1\" 2\n").is_err());
    }
}
