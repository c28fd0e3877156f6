//! The paper's numbers (`experiments/paper.toml`), by column and method, each column with the
//! place in the paper it comes from and the budget it was measured at.

use std::collections::BTreeMap;

use serde::Deserialize;

use crate::{Error, Result};

/// The text of `experiments/paper.toml`, compiled in.
pub const PAPER_TOML: &str = include_str!(concat!(
    env!("CARGO_MANIFEST_DIR"),
    "/../../experiments/paper.toml"
));

/// One column of the paper's numbers.
#[derive(Clone, Debug, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PaperColumn {
    /// Where in the paper (`Table I, Grid World 15×15 column (§V-A)`).
    pub source: String,
    /// The budget it was measured at (data, epochs, widths).
    pub budget: String,
    /// Test success in %, by method name: `[mean, std]`, or `[mean]` where the paper gives
    /// no spread.
    pub values: BTreeMap<String, Vec<f64>>,
}

impl PaperColumn {
    /// The paper's number for `method`, as `mean ± std` or `mean`.
    pub fn cell(&self, method: &str) -> Option<String> {
        match self.values.get(method)?.as_slice() {
            [mean, std] => Some(format!("{mean:.2} ± {std:.2}")),
            [mean] => Some(format!("{mean:.2}")),
            _ => None,
        }
    }
}

/// Every column of the paper's numbers, by key.
#[derive(Clone, Debug)]
pub struct PaperNumbers(pub BTreeMap<String, PaperColumn>);

impl PaperNumbers {
    /// The compiled-in table.
    ///
    /// # Errors
    /// [`Error::Experiment`] if the file does not parse, or a value is not one or two numbers.
    pub fn built_in() -> Result<Self> {
        Self::parse("experiments/paper.toml", PAPER_TOML)
    }

    /// Parses a table of the paper's numbers.
    ///
    /// # Errors
    /// As [`PaperNumbers::built_in`].
    pub fn parse(source_name: &str, text: &str) -> Result<Self> {
        let columns: BTreeMap<String, PaperColumn> = toml::from_str(text)
            .map_err(|e| crate::experiment::toml_error(source_name, text, &e))?;
        for (key, column) in &columns {
            for (method, v) in &column.values {
                if !(1..=2).contains(&v.len()) {
                    return Err(Error::experiment(
                        source_name,
                        format!(
                            "{key}.values.\"{method}\": expected [mean, std] or [mean], found {} numbers",
                            v.len()
                        ),
                    ));
                }
            }
        }
        Ok(Self(columns))
    }

    /// A column by key.
    pub fn column(&self, key: &str) -> Option<&PaperColumn> {
        self.0.get(key)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::Experiment;

    #[test]
    fn the_paper_table_parses_and_every_reference_to_it_resolves() {
        let paper = PaperNumbers::built_in().unwrap();
        assert_eq!(
            paper
                .column("graph128")
                .unwrap()
                .cell("MP-VIN R²⋊D8")
                .as_deref(),
            Some("72.17 ± 5.08")
        );
        for name in Experiment::built_in_names() {
            let e = Experiment::load(name).unwrap();
            for c in &e.columns {
                let Some(key) = &c.paper else { continue };
                let column = paper.column(key).unwrap_or_else(|| {
                    panic!("{name}: column {} names paper column {key}", c.name)
                });
                for method in column.values.keys() {
                    assert!(
                        e.methods.iter().any(|m| &m.name == method),
                        "{name}: the paper's {key} has `{method}`, which no method is called"
                    );
                }
            }
        }
    }

    #[test]
    fn a_value_of_three_numbers_is_refused() {
        let text = "[x]\nsource = \"s\"\nbudget = \"b\"\n[x.values]\n\"VIN\" = [1.0, 2.0, 3.0]\n";
        let err = PaperNumbers::parse("p.toml", text).unwrap_err().to_string();
        assert!(
            err.contains("x.values.\"VIN\": expected [mean, std] or [mean], found 3"),
            "{err}"
        );
    }
}
