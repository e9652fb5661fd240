"""The bundled data (presets, a sample trajectory, the IMU vibration spectrum, the TUM-VI rig), installed as the
package ``vio.data``: read it with ``importlib.resources.files("vio.data")``. ``README.md`` says what each file is
and where it came from."""
