# @package _global_
# Deep P-Network (paper §4, Eq. 11-14): KL-regularised smooth policy update, softmax policy.
algo:
  name: dpn
  family: dpn        # dpn: teaching signal Eq. 13, softmax(ηP) policy
  dueling: false
  operator: lse      # lse (the paper) | boltzmann (SADPP variant)
  loss: mse          # Eq. 14
learn:
  update_every: episode   # "updating of networks is operated in every episode"
