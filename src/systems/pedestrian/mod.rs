//! Pedestrians: the ETH/UCY benchmark's data ([`eth_ucy`]), the pedestrian
//! scene system with its causal neighbour rule ([`scene`]), joint rollouts of
//! whole crowds ([`crowd`]) and the training examples ([`dataset`]).

pub mod crowd;
pub mod dataset;
pub mod eth_ucy;
pub mod scene;
