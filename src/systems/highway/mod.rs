//! Highway vehicles (paper Section V): NGSIM readers, simulator, smoothing, six-car scenes.
