<additional>
    <!-- throughput downstream of the merge: one loop on each highway lane; no output files -->
    <inductionLoop id="down_0" lane="down_0" pos="300" period="60" file="NUL"/>
    <inductionLoop id="down_1" lane="down_1" pos="300" period="60" file="NUL"/>
</additional>
