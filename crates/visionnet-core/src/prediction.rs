//! The prediction network (Eq. 19-21).
