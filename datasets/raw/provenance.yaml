# Vendored raw files: where each came from, its licence and sha256 (checked at ingest).
files:
  sysid_benchmarks/actuator.mat:
    sha256: 35d1f95176afd856eb4fe0e2f87e3dff39657db8e6fcf7c531078c8f4eb571e4
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/actuator.mat
    origin: DaISy database (KU Leuven)
    licence: BSD-3-Clause
  sysid_benchmarks/ballbeam.dat:
    sha256: e9c48a4f7474953969d4950b4ef72558084b1995f776792ac0cbc80550e6ff42
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/ballbeam.dat
    origin: DaISy database (KU Leuven)
    licence: BSD-3-Clause
  sysid_benchmarks/drive.mat:
    sha256: 47d0825678d854d8a1bbcfb0ad1188026b853f69beb2067ea00cfd88d13dc4ca
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/drive.mat
    origin: Wigren, coupled electric drives
    licence: BSD-3-Clause
  sysid_benchmarks/dryer.dat:
    sha256: adcb2f5a1d9e174d08dd49f7f037626745b5e69cbda0bc1e8dca2a7c687d4538
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/dryer.dat
    origin: DaISy database (KU Leuven)
    licence: BSD-3-Clause
  sysid_benchmarks/gas_furnace.csv:
    sha256: ce46e11490a11ac254a959d42d5858f66b3c8013a1b667e553b3d890c67e4d43
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/gas_furnace.csv
    origin: Box and Jenkins, gas furnace series J
    licence: BSD-3-Clause
  sysid_benchmarks/identificationExample1.mat:
    sha256: 7af0eb7899c593ed97dae2bec148ce9606f0c767d350106239f8fb431eff64f6
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/identificationExample1.mat
    origin: synthetic system 4 of the thesis' Table 3, one realization
    licence: BSD-3-Clause
  sysid_benchmarks/identificationExample2.mat:
    sha256: 109312a58322cf05977473ff5494877159a4e2ab39371d75c7dcaeef5e8ca5f8
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/identificationExample2.mat
    origin: synthetic system 1 of the thesis' Table 3, one realization
    licence: BSD-3-Clause
  sysid_benchmarks/identificationExample3.mat:
    sha256: 37554c72696cdd347e9232ce41739ffc54a226577eafb9a896f0be2d32a5f6da
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/identificationExample3.mat
    origin: synthetic system 2 of the thesis' Table 3, one realization
    licence: BSD-3-Clause
  sysid_benchmarks/identificationExample4.mat:
    sha256: 9760991755779ff8cb841f7cc880e3029851bfbad0f933f947704e9737d6be41
    source: zhenwendai/RGP @ be679607d3457a1038a2fe39b36b816ea380ea39, datasets/system_identification/identificationExample4.mat
    origin: synthetic system 3 of the thesis' Table 3, one realization
    licence: BSD-3-Clause
  sarcos/sarcos_inv_test.mat:
    sha256: 161a59b5c3b4f4b404584323f181607b2acbe620eb134dc720760dc3f38f5cec
    source: Kaixhin/SARCOS @ bd4800d952ec1a9153cdc84a325ac796f140265e, sarcos_inv_test.mat
    origin: GPML SARCOS data (Vijayakumar et al.); every 10th row of the 66-experiment training recording
    licence: as distributed with GPML (research use)
    notes: >-
      4449 x 28 float64: 7 joint positions, 7 velocities, 7 accelerations, 7 torques.
      Experiment k (0-based) spans rows ceil(67.4 k) .. ceil(67.4 (k+1)) - 1; 10 Hz.
      Torque units are not stated in the file.
  bags/jackal_test2.bag:
    sha256: dfe8598a24e997c7a9646002552589e007ed7b92cf8e3fa70cac4d108e299ae7
    source: cra-ros-pkg/robot_localization @ 1cb953379378d13b3e0935ed73d0c7407bd80543, test/test2.bag
    origin: Jackal robot, 61 s, /imu/data and /jackal_velocity_controller/odom at 50 Hz
    licence: BSD-3-Clause
