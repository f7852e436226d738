"""GPS-SyNC pieces (paper Sec. 5; docs/platform-facts.md section 5), folders following the maths:
linear-Gaussian dynamics from samples (``lingauss``) and the LQG backward pass with a KL penalty
(``lqg``). The C-step/S-step loop (``train``) is built on these."""
