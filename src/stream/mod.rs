//! stream (placeholder until its issue lands).
