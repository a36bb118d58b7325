//! Mixture particle filter with the generator as implicit proposal (paper Section III-C).
