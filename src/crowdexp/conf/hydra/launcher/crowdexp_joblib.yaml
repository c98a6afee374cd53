# the default launcher of crowdexp train -m: Hydra's joblib launcher with n_jobs from the run
# config (n_jobs=...); any other launcher (hydra/launcher=basic, a plugin's) replaces it whole
defaults:
  - joblib
n_jobs: ${n_jobs}
