"""Dataset converters: WOD-E2E TFRecords and NAVSIM OpenScene logs + metric cache to driving samples.

Nothing here needs TensorFlow, the waymo package, nuplan-devkit or navsim. Importing this
package is cheap; the command modules (``waymo_cli``, ``navsim_cli``) import what they use.
"""
