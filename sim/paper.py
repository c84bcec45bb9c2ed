"""The paper's published numbers (Pang et al., Tables II and III), for side-by-side
tables. TABLE2 (K = M = N = L = 5): (estimation Tr(QP), control uᵀRu, state x̂ᵀQx̂, overall J)
per row, None where the paper reports "not converge"; TABLE3: overall J per scale, in the
order of SCALES."""

TABLE2 = {
    "random+modified_lqr": (108.33, 1897136202, 6173988263, 8071124573),
    "random+lqr": (108.33, 8157.11, 43777.50, 52042.96),
    "random+td3_ctrl": (108.41, 58.61, 2337.41, 2504.43),
    "round_robin+modified_lqr": (134.69, 7451458.74, 32602309.72, 40053903.15),
    "round_robin+lqr": (134.69, 16212.59, 85268.12, 101615.40),
    "round_robin+td3_ctrl": (138.04, 81.81, 2902.85, 3122.71),
    "persistent+modified_lqr": (99.41, 16635697.50, 43613727.11, 60249524.02),
    "persistent+lqr": (99.41, 3671.22, 21092.08, 24862.72),
    "persistent+td3_ctrl": (98.18, 64.78, 1961.32, 2124.28),
    "csi_greedy+modified_lqr": (61.57, 15003542.91, 34940948.69, 49944553.17),
    "csi_greedy+lqr": (61.57, 5723.14, 27333.63, 33118.35),
    "csi_greedy+td3_ctrl": (61.26, 49.36, 1570.45, 1681.06),
    "aoi_greedy+modified_lqr": (60.77, 33229.38, 145388.50, 178678.67),
    "aoi_greedy+lqr": (60.77, 442.66, 2016.48, 2519.92),
    "aoi_greedy+td3_ctrl": (60.75, 80.18, 1060.44, 1201.36),
    "td3_prio+lqr": (76.15, 171.13, 1554.48, 1801.76),
    "td3_prio+modified_lqr": None,  # "not converge" in the paper
    "td3_prio+td3_ctrl": (67.23, 52.31, 1071.68, 1203.14),
    "single_td3_round": (222.08, 130.36, 5598.62, 5598.62),
    "single_td3_thresh": (116.73, 58.77, 1880.19, 2055.68),
    "single_td3_prio": (66.99, 58.02, 1130.82, 1255.82),
    "gca": (52.21, 46.34, 760.10, 858.65),
}

# Table III: overall J at the seven scales (L, N, M), K = N; every DRL row there uses LayerNorm.
SCALES = ("L4-N5-M6", "L5-N5-M5", "L8-N10-M12", "L10-N10-M10", "L12-N15-M18", "L15-N15-M15",
          "L20-N20-M20")
TABLE3 = {
    "aoi_greedy+lqr": (1867237, 2519.92, 64589.39, 8975058, 641046.04, 27256173, 2422586.57),
    "aoi_greedy+td3_ctrl": (9504.11, 1201.36, 3003.25, 5479.01, 5340.31, 10083.39, 36124.73),
    "td3_prio+lqr": (26211.48, 1801.76, 2928.08, 24025.68, 19567.30, 20406.11, 114926.68),
    "td3_prio+td3_ctrl": (15898.98, 1203.14, 4604.62, 25321.05, 43510.40, 31898.73, 122493.84),
    "single_td3_prio": (9995.56, 1255.82, 3509.47, 19077.32, 55938.53, 33965.72, 96412.94),
    "gca": (8973.17, 858.65, 2214.60, 3418.03, 5049.50, 6239.07, 26274.48),
}
