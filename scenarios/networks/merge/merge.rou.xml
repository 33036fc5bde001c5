<routes>
    <!-- human drivers: SUMO's Krauss model with its dawdling (sigma); AVs: their speed is commanded by drivefed -->
    <vType id="human" carFollowModel="Krauss" sigma="0.5" length="5" minGap="2.5" maxSpeed="15" emissionClass="HBEFA3/PC_G_EU4"/>
    <vType id="av" length="5" minGap="2.5" maxSpeed="15" speedFactor="1" speedDev="0" emissionClass="HBEFA3/PC_G_EU4"/>
    <route id="through" edges="in out"/>
    <!-- the left lane ends at 300 m: its drivers cut in ahead of the AVs in the right lane -->
    <flow id="left" type="human" route="through" begin="0" end="180" vehsPerHour="1000" departLane="1" departSpeed="max"/>
    <flow id="right" type="human" route="through" begin="0" end="180" vehsPerHour="200" departLane="0" departSpeed="max"/>
    <flow id="avs" type="av" route="through" begin="2" end="180" vehsPerHour="500" departLane="0" departSpeed="max"/>
</routes>
