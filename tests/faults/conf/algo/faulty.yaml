# @package _global_
# Test-only algorithm (on hydra.searchpath in tests): DPN that fails on purpose for some seeds.
defaults:
  - dpn
algo:
  name: faulty
  family: faulty_agent
