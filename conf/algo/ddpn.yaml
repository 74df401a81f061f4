# @package _global_
# Dueling DPN (paper Eq. 16-17): V and A streams, A ≙ (1/η)·log π.
defaults:
  - dpn
algo:
  name: ddpn
  dueling: true
