"""What people read: plotly figures (offline, plotly.js inlined), rich tables and the main
job's report page.
"""
