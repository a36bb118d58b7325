//! The Lotka-Volterra predator-prey system (paper Section IV).
