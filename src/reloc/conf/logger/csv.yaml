# CSV metrics are always written (metrics.csv in each stage folder); choose extra dashboards with logger=
{}
