//! track (placeholder until its issue lands).
