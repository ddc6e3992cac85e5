//! The CLI's commands, one module each: they parse arguments into a [`crate::job::Job`],
//! call the application layer ([`crate::job`], [`crate::map`], [`crate::matching`]) and
//! print what it did. No work of their own beyond that.

pub mod bench;
pub mod index;
pub mod info;
pub mod inspect;
pub mod match_;
pub mod recover;
pub mod run;
pub mod vocab;

/// Prints the report, or the summary as JSON.
pub(crate) fn print_summary(s: &crate::sink::Summary, json: bool) {
    if json {
        println!("{}", serde_json::to_string_pretty(s).unwrap_or_default());
    } else {
        print!("{}", s.report());
    }
}
