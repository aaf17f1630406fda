//! CSV fields as RFC 4180 writes them: a field holding a comma, a quote or a line break is
//! quoted, its quotes doubled. One reader and one writer for every CSV sgloc reads or writes
//! (a plant's tube map, which a spreadsheet may have quoted, and the run's records, whose tube
//! names are the plant's text).

use std::borrow::Cow;

/// `text` as one CSV field (quoted too when spaces begin or end it, which the reader trims
/// off a field not quoted).
pub fn field(text: &str) -> Cow<'_, str> {
    if text.contains([',', '"', '\n', '\r']) || text.trim() != text {
        Cow::Owned(format!("\"{}\"", text.replace('"', "\"\"")))
    } else {
        Cow::Borrowed(text)
    }
}

/// The fields as one CSV line (no line break).
pub fn line<S: AsRef<str>>(fields: &[S]) -> String {
    fields
        .iter()
        .map(|f| field(f.as_ref()))
        .collect::<Vec<_>>()
        .join(",")
}

/// Why a CSV line cannot be split into fields (`field` counts from 1).
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum SplitError {
    #[error("field {field} opens a quote it never closes")]
    OpenQuote { field: usize },
    #[error("field {field}: `{after}` after its closing quote")]
    TextAfterQuote { field: usize, after: char },
}

/// The fields of one CSV line, each trimmed of the spaces around it (inside quotes they are
/// kept). Refused, saying where, when a quote is left open or text follows a closing quote.
pub fn split(line: &str) -> Result<Vec<String>, SplitError> {
    let mut fields = Vec::new();
    let mut chars = line.chars().peekable();
    loop {
        while chars.next_if(|c| *c == ' ' || *c == '\t').is_some() {}
        let mut value = String::new();
        if chars.next_if_eq(&'"').is_some() {
            loop {
                match chars.next() {
                    Some('"') if chars.next_if_eq(&'"').is_some() => value.push('"'),
                    Some('"') => break,
                    Some(c) => value.push(c),
                    None => {
                        return Err(SplitError::OpenQuote {
                            field: fields.len() + 1,
                        })
                    }
                }
            }
            while chars.next_if(|c| *c == ' ' || *c == '\t').is_some() {}
            match chars.peek() {
                None | Some(',') => {}
                Some(&after) => {
                    return Err(SplitError::TextAfterQuote {
                        field: fields.len() + 1,
                        after,
                    })
                }
            }
        } else {
            while let Some(c) = chars.next_if(|c| *c != ',') {
                value.push(c);
            }
            value.truncate(value.trim_end().len());
        }
        fields.push(value);
        if chars.next().is_none() {
            return Ok(fields);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn plain_fields_are_written_as_they_are() {
        assert_eq!(line(&["R3C60 HL", "12", ""]), "R3C60 HL,12,");
        assert_eq!(split("R3C60 HL,12,").unwrap(), ["R3C60 HL", "12", ""]);
        assert_eq!(split(" 1 , 2 ,3").unwrap(), ["1", "2", "3"]);
        assert_eq!(split("").unwrap(), [""]);
    }

    #[test]
    fn a_field_with_a_comma_or_quote_goes_both_ways() {
        let names = ["R3,C60", "the \"hot\" leg", "a\nb", " kept inside "];
        let written = line(&names);
        assert_eq!(
            written,
            "\"R3,C60\",\"the \"\"hot\"\" leg\",\"a\nb\",\" kept inside \""
        );
        assert_eq!(split(&written).unwrap(), names);
        // A spreadsheet's export, quoted and spaced.
        assert_eq!(
            split("12, \"in service\" ,\"\"").unwrap(),
            ["12", "in service", ""]
        );
    }

    #[test]
    fn broken_quoting_is_refused_with_its_field() {
        assert_eq!(
            split("1,\"R3C60").unwrap_err().to_string(),
            "field 2 opens a quote it never closes"
        );
        assert_eq!(
            split("\"R3\"C60,1").unwrap_err(),
            SplitError::TextAfterQuote {
                field: 1,
                after: 'C'
            }
        );
    }
}
