# Deft dataset catalog: one entry per dataset, built by `deft ingest NAME` (or --all).
# Relative paths resolve against datasets/raw/ (provenance in datasets/raw/provenance.yaml).
# Channel keys are the Parquet column names: u.NAME (input) or y.NAME (output).
# `a.u.`: the source states no unit. `period_known: false`: the source gives no
# sampling period; t counts samples (dt = 1), as in the thesis' benchmark.
# Splits and NARX histories (L_u, L_y) follow the thesis (Tables 2-4, appendix B.1).
datasets:
  # --- real-world benchmarks (thesis Table 4) ---
  actuator:
    description: Hydraulic actuator of a robot arm (DaISy/Sjoberg); valve opening -> oil pressure
    file: sysid_benchmarks/actuator.mat
    channels:
      u.valve_opening: {column: u, unit: a.u.}
      y.oil_pressure: {column: p, unit: a.u.}
    dt: 1.0
    period_known: false
    split: {train: 512, test: 512}
    history: {u: 10, y: 10}
  ballbeam:
    description: Ball and beam (DaISy 96.004); beam angle -> ball position
    file: sysid_benchmarks/ballbeam.dat
    channels:
      u.beam_angle: {column: 0, unit: a.u.}
      y.ball_position: {column: 1, unit: a.u.}
    dt: 0.1
    split: {train: 500, test: 500}
    history: {u: 10, y: 10}
  drive:
    description: Coupled electric drives (Wigren), experiment 1; input pulses -> pulley speed
    file: sysid_benchmarks/drive.mat
    channels:
      u.drive_input: {column: u1, unit: a.u.}
      y.pulley_speed: {column: z1, unit: a.u.}
    dt: 1.0
    period_known: false
    split: {train: 250, test: 250}
    history: {u: 10, y: 10}
  furnace:
    description: Box-Jenkins gas furnace (series J, 9 s sampling in the source); gas rate -> CO2 concentration
    file: sysid_benchmarks/gas_furnace.csv
    channels:
      u.gas_rate: {column: InputGasRate, unit: a.u.}
      y.co2: {column: CO2, unit: "%"}
    dt: 1.0
    period_known: false
    split: {train: 148, test: 148}
    history: {u: 3, y: 3}
  dryer:
    description: Hair dryer (DaISy 96.006); heater voltage -> outlet air temperature
    file: sysid_benchmarks/dryer.dat
    channels:
      u.heater_voltage: {column: 0, unit: V}
      y.air_temperature: {column: 1, unit: a.u.}
    dt: 1.0
    period_known: false
    split: {train: 500, test: 500}
    history: {u: 2, y: 2}
  # --- SARCOS forward dynamics at 10 Hz (datasets/raw/sarcos/README in provenance.yaml) ---
  sarcos:
    description: SARCOS 7-DoF arm forward dynamics, 66 experiments at 10 Hz; joint torques -> joint positions
    file: sarcos/sarcos_inv_test.mat
    channels:
      u.tau1: {column: "sarcos_inv_test[21]", unit: a.u.}
      u.tau2: {column: "sarcos_inv_test[22]", unit: a.u.}
      u.tau3: {column: "sarcos_inv_test[23]", unit: a.u.}
      u.tau4: {column: "sarcos_inv_test[24]", unit: a.u.}
      u.tau5: {column: "sarcos_inv_test[25]", unit: a.u.}
      u.tau6: {column: "sarcos_inv_test[26]", unit: a.u.}
      u.tau7: {column: "sarcos_inv_test[27]", unit: a.u.}
      y.q1: {column: "sarcos_inv_test[0]", unit: rad}
      y.q2: {column: "sarcos_inv_test[1]", unit: rad}
      y.q3: {column: "sarcos_inv_test[2]", unit: rad}
      y.q4: {column: "sarcos_inv_test[3]", unit: rad}
      y.q5: {column: "sarcos_inv_test[4]", unit: rad}
      y.q6: {column: "sarcos_inv_test[5]", unit: rad}
      y.q7: {column: "sarcos_inv_test[6]", unit: rad}
    dt: 0.1
    split: {experiment_rows: 67.4, train: 60, test: 6}
    history: {u: 2, y: 2}
  # --- synthetic systems (thesis Table 3), generated with a seed ---
  synthetic1:
    synthetic: {system: 1, seed: 1}
    history: {u: 1, y: 2}
  synthetic2:
    synthetic: {system: 2, seed: 2}
    history: {u: 1, y: 1}
  synthetic3:
    synthetic: {system: 3, seed: 3}
    history: {u: 1, y: 1}
  synthetic4:
    synthetic: {system: 4, seed: 4}
    history: {u: 1, y: 2}
  synthetic5:
    synthetic: {system: 5, seed: 5}
    history: {u: 1, y: 1}
  # --- the published realizations of systems 1-4 (RGP benchmark files) ---
  synthetic1-published:
    description: Table 3 system 1, published realization (identificationExample2.mat)
    file: sysid_benchmarks/identificationExample2.mat
    channels:
      u.u: {column: u, test_column: uNew, unit: a.u.}
      y.y: {column: y, test_column: yNew, unit: a.u.}
    dt: 1.0
    period_known: false
    split: by_column
    history: {u: 1, y: 2}
    test_noise_std: 0.29  # the test output is noise-free; Table 3's noise std
  synthetic2-published:
    description: Table 3 system 2, published realization (identificationExample3.mat)
    file: sysid_benchmarks/identificationExample3.mat
    channels:
      u.u: {column: u, test_column: uNew, unit: a.u.}
      y.y: {column: y, test_column: yNew, unit: a.u.}
    dt: 1.0
    period_known: false
    split: by_column
    history: {u: 1, y: 1}
    test_noise_std: 0.65  # the test output is noise-free; Table 3's noise std
  synthetic3-published:
    description: Table 3 system 3, published realization (identificationExample4.mat)
    file: sysid_benchmarks/identificationExample4.mat
    channels:
      u.u: {column: u, test_column: uNew, unit: a.u.}
      y.y: {column: y, test_column: yNew, unit: a.u.}
    dt: 1.0
    period_known: false
    split: by_column
    history: {u: 1, y: 1}
    test_noise_std: 0.07  # the test output is noise-free; Table 3's noise std
  synthetic4-published:
    description: Table 3 system 4, published realization (identificationExample1.mat)
    file: sysid_benchmarks/identificationExample1.mat
    channels:
      u.u: {column: u, test_column: uNew, unit: a.u.}
      y.y: {column: y, test_column: yNew, unit: a.u.}
    dt: 1.0
    period_known: false
    split: by_column
    history: {u: 1, y: 2}
    test_noise_std: 0.18  # the test output is noise-free; Table 3's noise std
  # --- a real robot log (ROS1 bag) ---
  jackal:
    bag: bags/jackal_test2.bag
    mapping: bags/jackal_test2.mapping.yaml
