"""A run directory in, figures out: summary.json and trajectory.csv, the networked run's
record from the supervisor's books, the MCAP recording with its derived channels, the report
(the paper's figures as PNG and HTML), comparisons of two runs and the summary as terminal
tables. Every function here works on a finished run; none needs a running process.
"""
