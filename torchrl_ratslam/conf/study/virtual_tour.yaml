# Virtual Tour (thesis Figs. 17-20): session 1 = 3/4 of an ellipse lap, session 2 = 3 laps from elsewhere
name: virtual_tour
tour: virtual
laps: 3.0          # laps of session 2
fps: 5.0
preset: virtual_tour
