//! Writes the extension module's type stubs (`python/camal/_camal.pyi`) from the
//! bindings' Rust signatures and doc comments: `cargo run -p camal-python --bin
//! stub_gen`. `tests/python_package.rs` checks that the committed stubs are current.

fn main() -> pyo3_stub_gen::Result<()> {
    _camal::stub_info()?.generate()
}
