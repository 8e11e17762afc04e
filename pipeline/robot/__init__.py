"""The robot end of the pipeline: the Nova 2 model, the Dobot TCP/IP V4 client, a simulated controller,
and planning / pre-flight / dispatch of a trial. SI units inside; mm and degrees only at the wire."""
