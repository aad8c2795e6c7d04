# The attribution study's criteria (README.md beside this file), fixed before its runs, in the form
# `tmcl report --criteria` reads (dashboards/criteria.py): each criterion is met where every check holds.
# Paired checks: per seed A - B of the metric, each run's mean over iterations 7-9, then the mean, sample
# std and 95 % t-interval over the seeds both ran. "ahead": the interval lies above 0; "no_gain": it
# contains 0 or lies below; "lower": it lies below 0; "not_lower": it contains 0 or lies above.
iterations: 7-9
level: 0.95
criteria:
  - id: a
    title: "Fig. 6a, heads alone: MH-PETS - PETS shows no gain"
    checks:
      - {a: mh_pets, b: pets, expect: no_gain}
    report: [test/group0/return, test/group1/return]
  - id: b
    title: "Fig. 6b, adaptive selection: T-MCL ahead of T-MCL non-adaptive"
    checks:
      - {a: tmcl, b: tmcl_non_adaptive, expect: ahead}
    report: [test/group0/return, test/group1/return]
  - id: c
    title: "Fig. 6c, the context: T-MCL ahead of T-MCL without context, and that ahead of PETS"
    checks:
      - {a: tmcl, b: tmcl_no_context, expect: ahead}
      - {a: tmcl_no_context, b: pets, expect: ahead}
    report: [test/group0/return, test/group1/return]
  - id: d
    title: "The heads beyond context: T-MCL ahead of CaDM"
    checks:
      - {a: tmcl, b: cadm, expect: ahead}
    report: [test/group0/return, test/group1/return]
  - id: e
    title: "Fig. 5, trajectory-wise assignment: T-MCL ahead of MCL, and MCL's final NMI ratio below T-MCL's in every seed"
    checks:
      - {a: tmcl, b: mcl, expect: ahead}
      - {a: mcl, b: tmcl, metric: model/assignment_nmi_ratio, iterations: final, expect: lower_every_seed}
    report: [test/group0/return, test/group1/return]
  - id: f
    title: "Fig. 3, meta-learning baselines: T-MCL ahead of GrBAL and of ReBAL; GrBAL - PETS and ReBAL - PETS show no gain"
    checks:
      - {a: tmcl, b: grbal, expect: ahead}
      - {a: tmcl, b: rebal, expect: ahead}
      - {a: grbal, b: pets, expect: no_gain}
      - {a: rebal, b: pets, expect: no_gain}
    report: [test/group0/return, test/group1/return]
  # (g): (a)-(f) on the heavy group's shared-episode model error (median over dimensions), 1 and 10 steps;
  # "lower" for "ahead", "not_lower" for "no gain"; each met where it holds at both step counts
  - id: g-a
    title: "(g) for (a): MH-PETS - PETS not lower on the heavy group's shared-episode model error"
    checks:
      - {a: mh_pets, b: pets, metric: test/group1/reference/model_error_1_median, expect: not_lower}
      - {a: mh_pets, b: pets, metric: test/group1/reference/model_error_10_median, expect: not_lower}
  - id: g-b
    title: "(g) for (b): T-MCL lower than T-MCL non-adaptive"
    checks:
      - {a: tmcl, b: tmcl_non_adaptive, metric: test/group1/reference/model_error_1_median, expect: lower}
      - {a: tmcl, b: tmcl_non_adaptive, metric: test/group1/reference/model_error_10_median, expect: lower}
  - id: g-c
    title: "(g) for (c): T-MCL lower than T-MCL without context, and that lower than PETS"
    checks:
      - {a: tmcl, b: tmcl_no_context, metric: test/group1/reference/model_error_1_median, expect: lower}
      - {a: tmcl, b: tmcl_no_context, metric: test/group1/reference/model_error_10_median, expect: lower}
      - {a: tmcl_no_context, b: pets, metric: test/group1/reference/model_error_1_median, expect: lower}
      - {a: tmcl_no_context, b: pets, metric: test/group1/reference/model_error_10_median, expect: lower}
  - id: g-d
    title: "(g) for (d): T-MCL lower than CaDM"
    checks:
      - {a: tmcl, b: cadm, metric: test/group1/reference/model_error_1_median, expect: lower}
      - {a: tmcl, b: cadm, metric: test/group1/reference/model_error_10_median, expect: lower}
  - id: g-e
    title: "(g) for (e): T-MCL lower than MCL"
    checks:
      - {a: tmcl, b: mcl, metric: test/group1/reference/model_error_1_median, expect: lower}
      - {a: tmcl, b: mcl, metric: test/group1/reference/model_error_10_median, expect: lower}
  - id: g-f
    title: "(g) for (f): T-MCL lower than GrBAL and ReBAL; GrBAL - PETS and ReBAL - PETS not lower"
    checks:
      - {a: tmcl, b: grbal, metric: test/group1/reference/model_error_1_median, expect: lower}
      - {a: tmcl, b: grbal, metric: test/group1/reference/model_error_10_median, expect: lower}
      - {a: tmcl, b: rebal, metric: test/group1/reference/model_error_1_median, expect: lower}
      - {a: tmcl, b: rebal, metric: test/group1/reference/model_error_10_median, expect: lower}
      - {a: grbal, b: pets, metric: test/group1/reference/model_error_1_median, expect: not_lower}
      - {a: grbal, b: pets, metric: test/group1/reference/model_error_10_median, expect: not_lower}
      - {a: rebal, b: pets, metric: test/group1/reference/model_error_1_median, expect: not_lower}
      - {a: rebal, b: pets, metric: test/group1/reference/model_error_10_median, expect: not_lower}
  - id: h
    title: "Added: selection finds the specialized head (T-MCL's share of steps on the nearest training mass's head above 1/3 on each group)"
    checks:
      - {a: tmcl, metric: test/group0/selection_nearest, expect: above, value: 0.3333333}
      - {a: tmcl, metric: test/group1/selection_nearest, expect: above, value: 0.3333333}
  - id: i
    title: "Added: the scaling study's specialization on five seeds (T-MCL's final NMI ratio, mean >= 0.6)"
    checks:
      - {a: tmcl, metric: model/assignment_nmi_ratio, iterations: final, expect: mean_at_least, value: 0.6}
  - id: pearl
    title: "PEARL at equal environment transitions (no verdict)"
    checks:
      - {a: tmcl, b: pearl, expect: report}
    report: [test/group0/return, test/group1/return]
