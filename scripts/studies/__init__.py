"""The thesis's study pipelines, without their environments.

Each module holds what one family of studies computes beyond the generic library:
its result rows and summaries, its figures, its programs. None imports MuJoCo: the
scripts build the environments (`envs_mjx`) and pass them in, then print and write.

  linear  chapters 3–4: the RBF-grid learners on the pendulum, the reacher and the finger
  cap     §5.3.1: KDPP on the two-finger bottle cap (fit replay, t-SNE map, the search)
  finger  §4.3.3: LUDPP / SADPP on the PAM finger (convergence, merging parts, figures)
"""
