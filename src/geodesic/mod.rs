//! geodesic (placeholder until its issue lands).
