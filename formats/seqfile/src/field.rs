//! One `name = value` entry of a header or of a frame, and the rules every name and value
//! obeys so that whatever is written reads back as the very same text.

/// A `name = value` entry: a header key or a per-frame field, with its value as raw text.
///
/// Names hold no whitespace, no `=` and no control characters; values hold no line break,
/// no control character other than tab, and no leading or trailing whitespace (the reader
/// trims it, so a value kept with it would not survive a round trip).
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Field {
    name: String,
    value: String,
}

/// A name or value that a sequence file cannot hold.
#[derive(Clone, Debug, PartialEq, Eq, thiserror::Error)]
pub enum FieldError {
    /// The name is empty or holds whitespace, `=` or a control character.
    #[error("field name {name:?} is empty or holds whitespace, '=' or a control character")]
    InvalidName {
        /// The name as given.
        name: String,
    },
    /// The value holds a line break or a control character, or starts or ends with
    /// whitespace.
    #[error(
        "value {value:?} of {name} holds a line break or control character, or starts or ends with whitespace"
    )]
    InvalidValue {
        /// The field's name.
        name: String,
        /// The value as given.
        value: String,
    },
    /// A field with a known meaning whose value does not have that meaning's form.
    #[error("{name} = {value:?} is not {expected}")]
    InvalidTypedValue {
        /// The field's name.
        name: String,
        /// The value as given.
        value: String,
        /// What the value must be.
        expected: &'static str,
    },
    /// A header key the writer derives from the sequence itself (`DimSize`, `ElementType`,
    /// ...), or a per-frame key (`Seq_Frame...`), given as a header field.
    #[error("{name} is written by the sequence itself and cannot be set as a header field")]
    Reserved {
        /// The name as given.
        name: String,
    },
}

impl Field {
    /// A field, after checking that the name and the value can be written and read back.
    ///
    /// # Errors
    /// [`FieldError::InvalidName`] or [`FieldError::InvalidValue`].
    pub fn new(name: impl Into<String>, value: impl Into<String>) -> Result<Field, FieldError> {
        let (name, value) = (name.into(), value.into());
        if !is_valid_name(&name) {
            return Err(FieldError::InvalidName { name });
        }
        if !is_valid_value(&value) {
            return Err(FieldError::InvalidValue { name, value });
        }
        Ok(Field { name, value })
    }

    /// A field from text the reader has already checked.
    pub(crate) fn checked(name: &str, value: &str) -> Field {
        debug_assert!(is_valid_name(name) && is_valid_value(value));
        Field {
            name: name.to_owned(),
            value: value.to_owned(),
        }
    }

    /// The name (header key or per-frame field name without the `Seq_FrameNNNN_` prefix).
    pub fn name(&self) -> &str {
        &self.name
    }

    /// The value, as raw text.
    pub fn value(&self) -> &str {
        &self.value
    }

    pub(crate) fn set_value(&mut self, value: String) {
        self.value = value;
    }
}

/// Whether `name` can be a header key or a per-frame field name.
pub(crate) fn is_valid_name(name: &str) -> bool {
    !name.is_empty()
        && name
            .chars()
            .all(|c| !c.is_whitespace() && !c.is_control() && c != '=')
}

/// Whether `value` reads back as itself after `key = value` is written.
pub(crate) fn is_valid_value(value: &str) -> bool {
    value.trim() == value && value.chars().all(|c| c == '\t' || !c.is_control())
}

/// Sets `name` to `value` in a list of fields: in place when the name is there, else at the
/// end.
pub(crate) fn set_in(fields: &mut Vec<Field>, field: Field) {
    match fields.iter_mut().find(|f| f.name == field.name) {
        Some(existing) => existing.set_value(field.value),
        None => fields.push(field),
    }
}

/// The value of `name` in a list of fields.
pub(crate) fn value_in<'a>(fields: &'a [Field], name: &str) -> Option<&'a str> {
    fields
        .iter()
        .find(|f| f.name == name)
        .map(|f| f.value.as_str())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_with_whitespace_equals_or_controls_are_refused() {
        for name in ["", "a b", "a=b", "a\tb", "a\u{1}", "\u{a0}x"] {
            assert!(
                matches!(Field::new(name, "v"), Err(FieldError::InvalidName { .. })),
                "{name:?}"
            );
        }
        assert!(Field::new("Seq:Odd_Name-1", "v").is_ok());
    }

    #[test]
    fn values_that_would_not_read_back_are_refused() {
        for value in [" a", "a ", "a\nb", "a\rb", "a\u{0}b", "\u{2003}x"] {
            assert!(
                matches!(Field::new("k", value), Err(FieldError::InvalidValue { .. })),
                "{value:?}"
            );
        }
        for value in ["", "a b\tc", "1 0 0 0 1 0 0 0 1", "Größe"] {
            assert!(Field::new("k", value).is_ok(), "{value:?}");
        }
    }
}
