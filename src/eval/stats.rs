//! Distribution statistics: Wasserstein-1, Kolmogorov-Smirnov, KDE likelihood, quantiles, minADE/minFDE.
