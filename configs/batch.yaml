# A batch: shared defaults, then jobs (each job's keys override the defaults).
# Run:  mocorecon batch configs/batch.yaml [--jobs 2] [--resume]
defaults:
  tracking_format: csv
  iterations: 20
  lambda: auto
  device: auto
jobs:
  - name: sub-01
    kspace: ../data/sub-01.h5
    tracking: ../data/sub-01_motion.csv
    cross_calibration: ../data/xcal.txt
    clock_offset: 12.5
    output: ../out/sub-01_moco.nii.gz
  - name: sub-02
    kspace: ../data/sub-02.h5
    tracking: ../data/sub-02.log
    tracking_format: xpace         # no cross_calibration: the patient-position default (in the sidecar's warnings)
    output: ../out/sub-02_moco.nii.gz
  - name: sub-02-uncorrected
    kspace: ../data/sub-02.h5
    motion_correction: false
    output: ../out/sub-02_nomoco.nii.gz
