# What `mocorecon demo` runs, as a config you can adapt. First write the data:
#   mocorecon simulate demo_data
# then:  mocorecon recon configs/demo.yaml
kspace: ../demo_data/kspace.h5
tracking: ../demo_data/motion.csv
tracking_format: csv
cross_calibration: ../demo_data/xcal.txt
clock_offset: 12.5
output: ../demo_data/corrected.nii.gz
motion_plot: ../demo_data/motion.png
iterations: 15
lambda: auto
