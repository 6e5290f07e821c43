//! The interaction network (Eq. 14-18).
