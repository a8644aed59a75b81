//! anyd's criterion benchmarks, in `benches/`; this library is empty. Each benchmark has a shell
//! script beside it that runs it against its peer and prints the ratio (`bench/lookup.sh`).
