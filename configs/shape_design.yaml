# Shape design (capabilities O1–O3), reduced to run on a 2-core CPU: the ellipse
# aspect ratio A that maximises the packing fraction of 24 frictionless ellipses jammed under
# pressure, by gradient (implicit dφ/dA), GA and GP surrogate, 6 jammed packings each, and a
# 5-point scan of φ(A) for the landscape. Literature: φ_J of frictionless ellipses peaks near
# A ≈ 0.6–0.7 (Donev et al. 2004; Mailman et al. 2009).
job: shape_design
family: ellipse
n_grains: 24
lower: 0.4
upper: 1.0
theta0: 0.9
measure: phi
goal: max
methods: [gradient, ga, surrogate]
budget: 6
scan: 5
seed: 0
jam: {pressure: 1.0e-4, force_tol: 1.0e-8, pressure_tol: 1.0e-8, max_steps: 400000, chunk: 10000}
