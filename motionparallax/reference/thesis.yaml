# The thesis' own numbers, typed in from its text (the one place they live; scripts/reproduce.py reads them).
#
#   "Autonomous Learning of Motion Parallax for Active Depth Perception", master's thesis, JAIST, 2015.
#   Source used: the plain-text extraction of the thesis PDF (sections 2.5.2, 3.3.2, 3.4.2).
#
# Tables: depths and output depths exactly as printed; `error_cm` is the thesis' error column, which the
# thesis prints as a magnitude (|output − input| in cm, also in tables 3.3/3.4 whose caption says
# "Ground Truth Depths − Output Depths").  Where the text extraction lost or garbled a cell, the value is
# recovered from the other two columns and `recovered:` says which cell and how.
# Figures: the thesis gives no numbers on its plots in the text; the values below are the ones its prose
# states about each figure (`quote`), with `kind` saying how to read them (approx / upper bound / range).

source: >-
  Autonomous Learning of Motion Parallax for Active Depth Perception, master's thesis, JAIST, 2015
  (text extraction of the PDF).

tables:
  table_3_1:
    title: "HOAP3 simulation result (training depths)"
    setting: "simulation (V-REP; here: the PyBullet scene, data=pybullet), depths 1.0-2.0 m in 10 cm steps"
    unit: m            # depth and output depth
    error_unit: cm
    rows:
      - {depth: 1.00, output: 1.02, error_cm: 2}
      - {depth: 1.10, output: 1.10, error_cm: 0}
      - {depth: 1.20, output: 1.20, error_cm: 0}
      - {depth: 1.30, output: 1.27, error_cm: 3}
      - {depth: 1.40, output: 1.47, error_cm: 7}
      - {depth: 1.50, output: 1.47, error_cm: 3}
      - {depth: 1.60, output: 1.60, error_cm: 0}
      - {depth: 1.70, output: 1.81, error_cm: 11}
      - {depth: 1.80, output: 1.86, error_cm: 6}
      - {depth: 1.90, output: 1.91, error_cm: 1}
      - {depth: 2.00, output: 1.99, error_cm: 1}
    mae_cm: 3.09       # 34 / 11, computed from the rows (the thesis states no MAE)
    recovered: >-
      The error cells of 1.40, 1.90 and 2.00 m are empty in the text extraction and those of 1.00, 1.10,
      1.20 and 1.60 m are garbled glyphs (an overlined 2, empty parentheses, a cup, a theta); all are
      |output − input| in cm, which every legible cell also equals.
  table_3_2:
    title: "HOAP3 simulation result (random depths)"
    setting: "simulation, depths not used in training"
    unit: m
    error_unit: cm
    rows:
      - {depth: 1.25, output: 1.29, error_cm: 4}
      - {depth: 1.53, output: 1.60, error_cm: 7}
      - {depth: 1.77, output: 1.86, error_cm: 9}
      - {depth: 1.92, output: 1.90, error_cm: 2}
    mae_cm: 5.5        # 22 / 4, computed from the rows
    recovered: >-
      The whole error column is empty in the text extraction: |output − input| in cm.  The last input depth
      reads "192" (decimal point lost): 1.92 m.
  table_3_3:
    title: "Experimental result (training depths)"
    setting: "real rig: one camera on an XY table, 4 lateral steps of 3 cm, depths 40-100 cm in 10 cm steps"
    unit: cm
    error_unit: cm
    rows:
      - {depth: 40, output: 35.34, error_cm: 4.66}
      - {depth: 50, output: 49.40, error_cm: 0.60}
      - {depth: 60, output: 54.33, error_cm: 5.67}
      - {depth: 70, output: 72.18, error_cm: 2.18}
      - {depth: 80, output: 83.45, error_cm: 3.45}
      - {depth: 90, output: 88.76, error_cm: 1.24}
      - {depth: 100, output: 91.98, error_cm: 8.02}
    mae_cm: 3.69       # 25.82 / 7, computed from the rows
  table_3_4:
    title: "Experimental result (random depths)"
    setting: "real rig, depths not used in training"
    unit: cm
    error_unit: cm
    rows:
      - {depth: 45, output: 47.90, error_cm: 2.90}
      - {depth: 65, output: 60.35, error_cm: 4.65}
      - {depth: 85, output: 88.76, error_cm: 3.76}
    mae_cm: 3.77       # 11.31 / 3, computed from the rows
    recovered: >-
      The input depth of the last row is missing in the text extraction: 88.76 − 3.76 = 85 cm (and the
      table's other rows step by 20 cm: 45, 65, 85).

figures:
  fig_2_11:
    what: "AME (eq. 2.16) of the vergence agent over training, multi-scale (section 2.5.2)"
    kind: approx
    value_px: 2.0
    quote: "We can see that the error is reduced over time and stays around 2 pixels."
    how: "stated in the text about the figure; the curve itself is not in the text extraction"
  fig_2_14:
    what: "vergence error while tracking step changes of the input disparity after training (figs. 2.13/2.14)"
    kind: upper_bound
    value_px: 1.0
    quote: "By neglecting the error between transition to a new disparity, the maximum error we get is only 1 pixels."
    how: "stated in the text; compared with our settled tracking error (the steps after each transition)"
  fig_3_8:
    what: "fixation AME of the parallax agent over training, simulation (section 3.3.2)"
    kind: range
    range_px: [1.0, 2.0]
    quote: "We can see that AME converges around 1 to 2 pixels."
    how: "stated in the text about the figure"
  fig_3_9:
    what: "error histogram of the depth head (the network's test split), simulation"
    kind: qualitative
    quote: "We can see that the most of the error is closed to zero."
    how: "no number is stated; shown for comparison by shape only"
  fig_3_14:
    what: "AME of the eye's shift on the rig"
    kind: none
    quote: "Figure 3.14 shows AME of pixel shifting."
    how: "no number is stated"
