# A single motion-corrected reconstruction. Relative paths resolve against this file's folder.
# Run:  mocorecon recon configs/recon.yaml        (any key: --set key=value)
kspace: ../data/scan.h5            # ISMRMRD HDF5 or Siemens twix .dat (opened read-only)
tracking: ../data/motion.csv       # motion log (csv: time,tx,ty,tz,qw,qx,qy,qz; xpace; matrices)
tracking_format: auto              # auto | csv | xpace | matrices
cross_calibration: ../data/xcal.txt  # patient_from_device 4x4 (file, inline list, or identity);
                                   # required for csv and matrices logs (a silent identity is wrong);
                                   # xpace: omit it for the header's patientPosition default
clock_offset: 0.0                  # s; log time + clock_offset = scanner time
tick: 0.0025                       # s per acquisition_time_stamp tick
reference_time: first_readout      # or a scanner time in s
out_of_range: error                # error | clamp: readouts outside the log
motion_correction: true
output: ../out/scan_moco.nii.gz    # .nii or .nii.gz; sidecar scan_moco.json next to it
complex: false                     # complex64 output instead of magnitude float32
motion_plot: ../out/scan_motion.png  # .png
iterations: 100                    # CG iteration cap (>= 1)
tolerance: 1e-6                    # CG relative residual (> 0)
image_tolerance: 0.01              # stop when the image is within 1% of where more iterations go (0: off)
lambda: auto                       # Tikhonov weight relative to diag(E^H E); auto: 1e-3 still, 0.01 moving, 0.2 non-Cartesian
density_compensation: auto         # non-Cartesian weights: auto (ramp for radial, Pipe-Menon otherwise) | none | pipe_menon | ramp
backend: auto                      # auto | finufft | cufinufft | torchkbnufft
device: cpu                        # cpu | cuda | auto
coil_mode: auto                    # auto | static | dominant | states
max_states: 4
kspace_sign: auto                  # auto (conjugate Siemens) | ismrmrd | conjugate
prewhiten: true                    # use noise readouts when present
calibration_size: 24               # central k-space lines for coil-map estimation
coil_maps_method: auto             # auto (ESPIRiT with a fully sampled calibration region, else Walsh) | espirit | walsh
virtual_coils: 0                   # SVD coil compression to N virtual coils (0: off)
coil_compression: 0.0              # or to the fewest that keep this energy fraction (0: off)
max_memory: auto                   # e.g. 8G; auto: 75% of the available memory / MOCORECON_JOBS
