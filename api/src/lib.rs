//! The `anyd` command and HTTP service.
