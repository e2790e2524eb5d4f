//! Episode and seed ranges as users type them on a command line or in a script.

use std::ops::Range;

use crate::error::EvalError;

/// `a..b` (end excluded) or a single number `a` (the range `a..a+1`), within `0..limit`;
/// errors name `flag` and the text given.
pub fn parse_range(flag: &str, text: &str, limit: usize) -> Result<Range<usize>, EvalError> {
    let refuse = |reason: String| EvalError::Range { flag: flag.into(), text: text.into(), reason };
    let number = |s: &str, what: &str| {
        s.trim().parse::<usize>().map_err(|_| refuse(format!("{what} {s:?} is not a number")))
    };
    let range = match text.split_once("..") {
        Some((start, end)) => number(start, "start")?..number(end, "end")?,
        None => {
            let only = text
                .trim()
                .parse::<usize>()
                .map_err(|_| refuse("expected a..b or a number".into()))?;
            only..only.saturating_add(1)
        }
    };
    if range.is_empty() || range.end > limit {
        return Err(refuse(format!("must be a non-empty range within 0..{limit}")));
    }
    Ok(range)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_and_single_numbers() {
        assert_eq!(parse_range("--seeds", "0..50", usize::MAX).unwrap(), 0..50);
        assert_eq!(parse_range("--seeds", " 7 ", usize::MAX).unwrap(), 7..8);
        assert_eq!(parse_range("--episodes", "3..4", 206).unwrap(), 3..4);
    }

    #[test]
    fn refusals_name_the_flag_and_the_text() {
        for (text, says) in [
            ("5..5", "non-empty"),
            ("0..207", "within 0..206"),
            ("a..3", "start \"a\" is not a number"),
            ("0..x", "end \"x\" is not a number"),
            ("many", "expected a..b or a number"),
            ("18446744073709551615", "within 0..206"),
        ] {
            let message = parse_range("--episodes", text, 206).unwrap_err().to_string();
            assert!(message.starts_with(&format!("--episodes {text:?}: ")), "{message}");
            assert!(message.contains(says), "{text}: {message}");
        }
    }
}
