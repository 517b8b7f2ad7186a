//! Class names carried in an ONNX model's metadata.
//!
//! Ultralytics exports (YOLOv8, YOLO11) write the custom metadata key `names` as the Python
//! `repr` of a dict from class index to name, e.g. `{0: 'person', 1: 'bicycle'}`; some tools
//! write a list literal instead (`['person', 'bicycle']`). [`parse_class_names`] reads both.
//! The text comes from a file a site brings, so it is parsed strictly (keys 0..n−1, each
//! once) and bounded ([`MAX_CLASSES`], [`MAX_NAME_LEN`]); anything else is an error, never a
//! guess.

/// The metadata key Ultralytics writes the class names under.
pub const NAMES_KEY: &str = "names";
/// Most classes a model may declare (a bound on untrusted input; COCO has 80, LVIS 1203).
pub const MAX_CLASSES: usize = 4096;
/// Longest class name accepted, bytes.
pub const MAX_NAME_LEN: usize = 256;

/// Why a `names` string could not be read.
#[derive(Debug, Clone, PartialEq, Eq, thiserror::Error)]
pub enum NamesError {
    /// The text is not a dict `{int: 'str', …}` or a list `['str', …]`.
    #[error("class names metadata, byte {at}: expected {expected}")]
    Syntax { at: usize, expected: &'static str },
    /// A dict key appears twice.
    #[error("class names metadata: index {index} given twice")]
    DuplicateIndex { index: usize },
    /// The dict keys are not 0..n−1.
    #[error("class names metadata: {count} names but no name for index {missing}")]
    MissingIndex { missing: usize, count: usize },
    /// More names, or a longer name, than the bounds allow.
    #[error("class names metadata: {what}")]
    TooLarge { what: String },
    /// No names at all.
    #[error("class names metadata is empty")]
    Empty,
}

/// Reads class names from an Ultralytics-style `names` value: a Python dict literal with
/// integer keys 0..n−1 and quoted string values, or a list literal of quoted strings.
/// Returns the names in index order.
pub fn parse_class_names(text: &str) -> Result<Vec<String>, NamesError> {
    let mut p = Parser {
        s: text.as_bytes(),
        i: 0,
    };
    p.ws();
    let names = match p.peek() {
        Some(b'{') => p.dict()?,
        Some(b'[') => p.list()?,
        _ => return Err(p.err("'{' or '['")),
    };
    p.ws();
    if p.i != p.s.len() {
        return Err(p.err("end of text"));
    }
    if names.is_empty() {
        return Err(NamesError::Empty);
    }
    Ok(names)
}

struct Parser<'a> {
    s: &'a [u8],
    i: usize,
}

impl Parser<'_> {
    fn peek(&self) -> Option<u8> {
        self.s.get(self.i).copied()
    }

    fn err(&self, expected: &'static str) -> NamesError {
        NamesError::Syntax {
            at: self.i,
            expected,
        }
    }

    fn ws(&mut self) {
        while self.peek().is_some_and(|c| c.is_ascii_whitespace()) {
            self.i += 1;
        }
    }

    fn eat(&mut self, c: u8) -> bool {
        self.ws();
        if self.peek() == Some(c) {
            self.i += 1;
            true
        } else {
            false
        }
    }

    /// `{k: 'v', …}` (a trailing comma allowed, as Python allows it).
    fn dict(&mut self) -> Result<Vec<String>, NamesError> {
        self.i += 1;
        let mut slots: Vec<Option<String>> = Vec::new();
        let mut count = 0usize;
        loop {
            if self.eat(b'}') {
                break;
            }
            self.ws();
            let index = self.int()?;
            if !self.eat(b':') {
                return Err(self.err("':'"));
            }
            self.ws();
            let name = self.string()?;
            if index >= MAX_CLASSES {
                return Err(NamesError::TooLarge {
                    what: format!("index {index}, at most {MAX_CLASSES} classes"),
                });
            }
            if slots.len() <= index {
                slots.resize(index + 1, None);
            }
            if slots[index].replace(name).is_some() {
                return Err(NamesError::DuplicateIndex { index });
            }
            count += 1;
            if self.eat(b',') {
                continue;
            }
            if self.eat(b'}') {
                break;
            }
            return Err(self.err("',' or '}'"));
        }
        let mut names = Vec::with_capacity(slots.len());
        for (missing, slot) in slots.into_iter().enumerate() {
            match slot {
                Some(name) => names.push(name),
                None => return Err(NamesError::MissingIndex { missing, count }),
            }
        }
        Ok(names)
    }

    /// `['a', 'b', …]`.
    fn list(&mut self) -> Result<Vec<String>, NamesError> {
        self.i += 1;
        let mut names = Vec::new();
        loop {
            if self.eat(b']') {
                break;
            }
            self.ws();
            names.push(self.string()?);
            if names.len() > MAX_CLASSES {
                return Err(NamesError::TooLarge {
                    what: format!("more than {MAX_CLASSES} classes"),
                });
            }
            if self.eat(b',') {
                continue;
            }
            if self.eat(b']') {
                break;
            }
            return Err(self.err("',' or ']'"));
        }
        Ok(names)
    }

    /// A non-negative decimal integer.
    fn int(&mut self) -> Result<usize, NamesError> {
        let start = self.i;
        let mut v = 0usize;
        while let Some(c @ b'0'..=b'9') = self.peek() {
            v = v
                .checked_mul(10)
                .and_then(|v| v.checked_add(usize::from(c - b'0')))
                .ok_or(NamesError::TooLarge {
                    what: "index does not fit".into(),
                })?;
            self.i += 1;
        }
        if self.i == start {
            return Err(self.err("a class index"));
        }
        Ok(v)
    }

    /// A Python string literal in single or double quotes with the escapes `repr` writes
    /// (`\\`, `\'`, `\"`, `\n`, `\t`, `\r`, `\xNN`, `\uNNNN`).
    fn string(&mut self) -> Result<String, NamesError> {
        let quote = match self.peek() {
            Some(q @ (b'\'' | b'"')) => q,
            _ => return Err(self.err("a quoted class name")),
        };
        self.i += 1;
        let mut out = String::new();
        loop {
            let Some(c) = self.peek() else {
                return Err(self.err("a closing quote"));
            };
            if c == quote {
                self.i += 1;
                break;
            }
            if c == b'\\' {
                self.i += 1;
                let e = self.peek().ok_or_else(|| self.err("an escape"))?;
                self.i += 1;
                match e {
                    b'\\' | b'\'' | b'"' => out.push(char::from(e)),
                    b'n' => out.push('\n'),
                    b't' => out.push('\t'),
                    b'r' => out.push('\r'),
                    b'x' => out.push(self.hex(2)?),
                    b'u' => out.push(self.hex(4)?),
                    _ => return Err(self.err("a known escape")),
                }
            } else {
                // Copy one UTF-8 character (the input is a &str, so boundaries are valid).
                let len = utf8_len(c);
                let end = (self.i + len).min(self.s.len());
                match std::str::from_utf8(&self.s[self.i..end]) {
                    Ok(ch) => out.push_str(ch),
                    Err(_) => return Err(self.err("UTF-8 text")),
                }
                self.i = end;
            }
            if out.len() > MAX_NAME_LEN {
                return Err(NamesError::TooLarge {
                    what: format!("a class name longer than {MAX_NAME_LEN} bytes"),
                });
            }
        }
        Ok(out)
    }

    fn hex(&mut self, digits: usize) -> Result<char, NamesError> {
        let end = self.i + digits;
        let text = self
            .s
            .get(self.i..end)
            .and_then(|b| std::str::from_utf8(b).ok())
            .ok_or_else(|| self.err("hex digits"))?;
        let v = u32::from_str_radix(text, 16).map_err(|_| self.err("hex digits"))?;
        self.i = end;
        char::from_u32(v).ok_or_else(|| self.err("a valid character"))
    }
}

fn utf8_len(first: u8) -> usize {
    match first {
        0x00..=0x7f => 1,
        0xc0..=0xdf => 2,
        0xe0..=0xef => 3,
        _ => 4,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    #[test]
    fn reads_ultralytics_dict_and_list() {
        let names = parse_class_names("{0: 'person', 1: 'bicycle', 2: \"it's\"}").unwrap();
        assert_eq!(names, ["person", "bicycle", "it's"]);
        // Keys out of order are placed by index.
        let names = parse_class_names("{1: 'b', 0: 'a',}").unwrap();
        assert_eq!(names, ["a", "b"]);
        let names = parse_class_names(" ['x', 'y\\'z', '\\u00e9t\\xe9'] ").unwrap();
        assert_eq!(names, ["x", "y'z", "été"]);
        assert_eq!(parse_class_names("{0: 'grüße'}").unwrap(), ["grüße"]);
    }

    #[test]
    fn refuses_what_is_not_a_clean_index() {
        assert!(matches!(
            parse_class_names("{0: 'a', 0: 'b'}"),
            Err(NamesError::DuplicateIndex { index: 0 })
        ));
        assert!(matches!(
            parse_class_names("{0: 'a', 2: 'c'}"),
            Err(NamesError::MissingIndex {
                missing: 1,
                count: 2
            })
        ));
        assert_eq!(parse_class_names("{}"), Err(NamesError::Empty));
        for bad in [
            "",
            "person",
            "{0: person}",
            "{'0': 'a'}",
            "{0: 'a'",
            "{0 'a'}",
            "{0: 'a'} x",
            "['a' 'b']",
            "{-1: 'a'}",
            "{0: 'a\\q'}",
            "{99999999999999999999999: 'a'}",
            "{5000: 'a'}",
        ] {
            assert!(parse_class_names(bad).is_err(), "{bad:?} accepted");
        }
        let long = format!("['{}']", "a".repeat(MAX_NAME_LEN + 1));
        assert!(matches!(
            parse_class_names(&long),
            Err(NamesError::TooLarge { .. })
        ));
    }

    /// The Python `repr` of a str (what Ultralytics writes): single quotes unless the text
    /// holds one and no double quote.
    fn python_repr(s: &str) -> String {
        let quote = if s.contains('\'') && !s.contains('"') {
            '"'
        } else {
            '\''
        };
        let mut out = String::from(quote);
        for c in s.chars() {
            match c {
                '\\' => out.push_str("\\\\"),
                '\n' => out.push_str("\\n"),
                '\t' => out.push_str("\\t"),
                '\r' => out.push_str("\\r"),
                c if c == quote => {
                    out.push('\\');
                    out.push(c);
                }
                c if (c as u32) < 0x20 => out.push_str(&format!("\\x{:02x}", c as u32)),
                c => out.push(c),
            }
        }
        out.push(quote);
        out
    }

    proptest! {
        #[test]
        fn round_trips_python_repr(names in proptest::collection::vec("[ -~\u{e0}-\u{ff}\n\t]{0,24}", 1..40)) {
            let text = format!(
                "{{{}}}",
                names
                    .iter()
                    .enumerate()
                    .map(|(i, n)| format!("{i}: {}", python_repr(n)))
                    .collect::<Vec<_>>()
                    .join(", ")
            );
            prop_assert_eq!(parse_class_names(&text).unwrap(), names);
        }

        #[test]
        fn never_panics(text in "\\PC{0,64}") {
            let _ = parse_class_names(&text);
        }
    }
}
