<!-- lightslice-mi dark hall: a 40 m x 10 m x 30 m hall with dark walls, lit only by one small sphere
     light (5 cm radius) behind the camera, which looks into a corner of the hall. Authored for this project (CC0)
     from Mitsuba's analytic shapes. Parameters as in ../shared/scenes. -->
<scene version="3.0.0">
    <default name="integrator" value="path"/>
    <default name="max_depth" value="8"/>
    <default name="spp" value="16"/>
    <default name="resx" value="320"/>
    <default name="resy" value="180"/>

    <integrator type="$integrator">
        <integer name="max_depth" value="$max_depth"/>
    </integrator>

    <sensor type="perspective">
        <float name="fov" value="65"/>
        <string name="fov_axis" value="x"/>
        <transform name="to_world">
            <lookat origin="-12.5, 2.2, -7.5" target="-18, 1.2, -13" up="0, 1, 0"/>
        </transform>
        <sampler type="independent">
            <integer name="sample_count" value="$spp"/>
        </sampler>
        <film type="hdrfilm">
            <integer name="width" value="$resx"/>
            <integer name="height" value="$resy"/>
            <rfilter type="gaussian"/>
        </film>
    </sensor>

    <bsdf type="diffuse" id="wall"><rgb name="reflectance" value="0.30, 0.29, 0.27"/></bsdf>
    <bsdf type="diffuse" id="light_grey"><rgb name="reflectance" value="0.65, 0.65, 0.62"/></bsdf>
    <bsdf type="roughconductor" id="steel">
        <string name="material" value="Cr"/>
        <float name="alpha" value="0.3"/>
    </bsdf>

    <!-- the hall: x in [-20, 20], y in [0, 10], z in [-15, 15], two-sided walls -->
    <shape type="cube">
        <transform name="to_world"><scale x="20" y="5" z="15"/><translate y="5"/></transform>
        <bsdf type="twosided"><ref id="wall"/></bsdf>
    </shape>
    <shape type="cube"> <!-- column -->
        <transform name="to_world"><scale x="0.4" y="5" z="0.4"/><translate x="-14" y="5" z="-11"/></transform>
        <ref id="wall"/>
    </shape>
    <shape type="cube"> <!-- crates -->
        <transform name="to_world"><scale x="0.6" y="0.6" z="0.6"/><rotate y="1" angle="20"/><translate x="-17.2" y="0.6" z="-12.2"/></transform>
        <ref id="light_grey"/>
    </shape>
    <shape type="cube">
        <transform name="to_world"><scale x="0.4" y="0.4" z="0.4"/><rotate y="1" angle="-15"/><translate x="-15.6" y="0.4" z="-13.0"/></transform>
        <ref id="light_grey"/>
    </shape>
    <shape type="sphere">
        <point name="center" x="-16.2" y="0.5" z="-10.6"/>
        <float name="radius" value="0.5"/>
        <ref id="steel"/>
    </shape>

    <shape type="sphere"> <!-- the light, out of view -->
        <point name="center" x="-11.0" y="3.2" z="-6.0"/>
        <float name="radius" value="0.05"/>
        <emitter type="area"><rgb name="radiance" value="40000, 36000, 30000"/></emitter>
    </shape>
</scene>
